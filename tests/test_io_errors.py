"""The one-line quoting of caught exceptions (quadtk.io.errors)."""

from quadtk.io.errors import one_line


def test_one_line_names_the_type_and_joins_lines():
    assert one_line(ValueError("bad\n  header\tbytes ")) == "ValueError: bad header bytes"
    assert one_line(EOFError()) == "EOFError"
    assert one_line(OSError(28, "No space left on device")) == "OSError: [Errno 28] No space left on device"
