"""docs/design.md: its contents and cross-references resolve, and every section the code cites exists."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "design.md"
SECTION = r"§(\d+(?:\.\d+)?)"


def _design():
    text = DESIGN.read_text()
    anchors = set(re.findall(r'<a id="([a-z0-9-]+)"></a>', text))
    numbers = set(re.findall(r"^#{2,3} (\d+(?:\.\d+)?)\.? ", text, re.M))
    return text, anchors, numbers


def test_every_section_has_an_anchor_and_every_link_resolves():
    text, anchors, numbers = _design()
    lines = text.splitlines()
    headings = [i for i, ln in enumerate(lines) if re.match(r"#{2,3} \d", ln)]
    assert len(headings) == len(numbers) >= 9
    for i in headings:
        assert re.fullmatch(r'<a id="[a-z0-9-]+"></a>', lines[i - 1]), f"no anchor above {lines[i]!r}"
    links = set(re.findall(r"\]\(#([a-z0-9-]+)\)", text))
    assert links <= anchors, f"links without an anchor: {sorted(links - anchors)}"
    assert anchors <= links, f"sections missing from the contents: {sorted(anchors - links)}"
    cited = set(re.findall(SECTION, text))
    assert cited <= numbers, f"§ references to no section: {sorted(cited - numbers)}"


def test_sections_cited_in_the_code_exist():
    _, _, numbers = _design()
    files = [*ROOT.glob("quadtk/**/*.py"), *ROOT.glob("cli/*.py"), *ROOT.glob("benchmarks/*.py"),
             *ROOT.glob("examples/*.py"), ROOT / "README.md"]
    cited = 0
    for path in files:
        text = path.read_text()
        assert "DESIGN.md" not in text, f"{path.relative_to(ROOT)} cites a DESIGN.md outside the repository"
        for ref in re.findall(r"docs/design\.md( [^)\n]*)", text):
            for n in re.findall(SECTION, ref):
                assert n in numbers, f"{path.relative_to(ROOT)} cites docs/design.md §{n}, which does not exist"
                cited += 1
    assert cited >= 12
