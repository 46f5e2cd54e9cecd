"""Numerical constants of the mixture op, shared by the PyTorch twin and the Taichi kernels."""

T_FLOOR = 1e-6  # |t| is floored here before its logarithm (metres)
Q_CAP = 1.0 - 1e-4  # q is capped below 1 inside log(1 - q)
EXP_MAX = 60.0  # exponents are capped here (outside any support; keeps exp finite in float32)
SEM_EPS = 1e-9  # below this evidence sum_i a_i q_i the class distribution is uniform
