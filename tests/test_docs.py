"""The docs that are generated or promised: the option reference in docs/USAGE.md is the one the
config's field docs give (``python -m pemjax options``), every config key has a doc, and the
README is a landing page whose first lines are the two commands a newcomer needs."""
import dataclasses

from conftest import ROOT
from pemjax.config import SECTIONS, Config, PEMConfig
from pemjax.cli.options import BEGIN, END, block, field_docs


def test_usage_holds_the_generated_option_reference():
    text = (ROOT / "docs" / "USAGE.md").read_text()
    assert text.count(BEGIN) == 1 and text.count(END) == 1
    committed = text[text.index(BEGIN):text.index(END) + len(END)]
    assert committed == block(), "docs/USAGE.md's option table is stale: regenerate it with `python -m pemjax options`"


def test_every_config_key_is_documented():
    for cls in (Config, PEMConfig, *SECTIONS.values()):
        docs = field_docs(cls)
        missing = [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)]
        assert not missing, f"{cls.__name__} fields without a `#:` doc: {missing}"


def test_readme_is_a_landing_page():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 150
    head = "\n".join(lines[:6])
    assert "make train ENV=spread" in head and "make test" in head


def test_every_relative_link_and_picture_in_the_docs_is_a_committed_file():
    import re
    import subprocess

    tracked = set(subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                                 check=True).stdout.split())
    docs = [f for f in tracked if f.endswith(".md")]
    broken = []
    for doc in docs:
        base = (ROOT / doc).parent
        for target in re.findall(r"\]\(([^)\s]+)\)", (ROOT / doc).read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue   # a web address or an anchor in the same page
            path = (base / target.split("#")[0]).resolve()
            rel = str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)
            if rel not in tracked and not any(t.startswith(rel.rstrip("/") + "/") for t in tracked):
                broken.append(f"{doc} -> {target}")
    assert not broken, f"links to files that are not committed: {broken}"
