"""The documents cannot drift from the code: every relative link and image in README.md and docs/ points at a file
(and heading) that exists, and every command in a fenced block that runs a script (`python macd_...`, `python
benchmark.py`) parses with the current flags."""
import glob
import os
import re
import shlex
import sys

import pytest
import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import benchmark  # noqa: E402
import macd_mamujoco  # noqa: E402
import macd_smac  # noqa: E402

DOCS = [os.path.join(ROOT, "README.md")] + sorted(glob.glob(os.path.join(ROOT, "docs", "*.md")))
CLI = {"macd_mamujoco.py": macd_mamujoco.Args, "macd_smac.py": macd_smac.Args, "benchmark.py": benchmark.Grid}


def read(path):
    with open(path) as f:
        return f.read()


def anchors(path):
    """GitHub's anchors of a Markdown file's headings."""
    text = re.sub(r"(?ms)^```.*?^```", "", read(path))
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in re.findall(r"(?m)^#+ (.*)$", text)}


def links(path):
    text = re.sub(r"(?ms)^```.*?^```", "", read(path))
    return [t for t in re.findall(r"\]\(([^)\s]+)\)", text) if not re.match(r"[a-z]+:", t)]


def commands(path):
    """The lines of fenced blocks that run one of the scripts, continuation lines joined, as argument lists."""
    out = []
    for block in re.findall(r"(?ms)^```[^\n]*\n(.*?)^```", read(path)):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            while words and re.fullmatch(r"[A-Z_]+=\S*", words[0]):  # OMP_NUM_THREADS=1 python ...
                words = words[1:]
            if len(words) >= 2 and words[0] == "python" and words[1] in CLI:
                out.append(words[1:])
    return out


@pytest.mark.parametrize("path", DOCS, ids=lambda p: os.path.relpath(p, ROOT))
def test_every_relative_link_and_image_exists(path):
    for link in links(path):
        file, _, anchor = link.partition("#")
        target = os.path.normpath(os.path.join(os.path.dirname(path), file)) if file else path
        assert os.path.exists(target), f"{os.path.relpath(path, ROOT)}: {link} does not exist"
        if anchor and target.endswith(".md"):
            assert anchor in anchors(target), f"{os.path.relpath(path, ROOT)}: {link}: no such heading"


@pytest.mark.parametrize("path", DOCS, ids=lambda p: os.path.relpath(p, ROOT))
def test_every_command_parses_with_the_current_flags(path, capsys):
    for script, *flags in commands(path):
        try:
            parsed = tyro.cli(CLI[script], args=flags)
        except SystemExit:
            pytest.fail(f"{os.path.relpath(path, ROOT)}: python {script} {shlex.join(flags)}\n"
                        f"{capsys.readouterr().err[-1000:]}")
        grid = getattr(parsed, "grid", None)
        if grid and not grid.startswith(".."):  # a grid file in this checkout (not a worktree's relative path)
            assert os.path.isfile(os.path.join(ROOT, grid)), f"{os.path.relpath(path, ROOT)}: no grid file {grid}"


def test_the_checks_find_what_they_check():
    readme = commands(os.path.join(ROOT, "README.md"))
    assert ["macd_mamujoco.py", "--cf-horizon", "8"] in readme and ["macd_smac.py", "--map-name", "2s3z"] in readme
    assert sum(len(commands(p)) for p in DOCS) >= 20 and sum(len(links(p)) for p in DOCS) >= 20
    assert "paper-to-code-both-scripts" in anchors(os.path.join(ROOT, "docs", "method.md"))
