"""benchmarks/_report.py: each script replaces only its own marked section of BENCHMARKS.md."""

from benchmarks._report import markers, write_section


def test_write_section_replaces_only_its_own_part(tmp_path):
    path = tmp_path / "B.md"
    path.write_text("# Bench\n\n<!-- other:start -->\nkeep me\n<!-- other:end -->\n")
    start, end = markers("mine")
    write_section(path, "mine", f"{start}\none\n{end}")
    write_section(path, "mine", f"{start}\ntwo\n{end}")
    text = path.read_text()
    assert "keep me" in text and "two" in text and "one" not in text
    assert text.count(start) == 1 and text.count(end) == 1


def test_write_section_creates_the_file(tmp_path):
    path = tmp_path / "new.md"
    start, end = markers("mine")
    write_section(path, "mine", f"{start}\nx\n{end}")
    assert path.read_text().startswith("# Benchmarks") and "x" in path.read_text()


def test_section_notes_are_read_back_once_each(tmp_path):
    from benchmarks._report import section_notes

    path = tmp_path / "B.md"
    start, end = markers("mine")
    path.write_text(f"# B\n\n- outside\n{start}\n| a | b |\n- one: how\n- two\n- one: how\n{end}\n- after\n")
    assert section_notes(path, "mine") == ["one: how", "two"]
    assert section_notes(path, "other") == [] and section_notes(tmp_path / "none.md", "mine") == []
