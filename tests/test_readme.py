"""The README's shell commands, run as written: every ```bash block of README.md as one bash script in a fresh
folder, with the venv's `npslam` and `python` first on PATH. Two things keep it cheap, and both are said here:
`npslam simulate` and `npslam run` get `--set simulate.n_poses=N_POSES` appended (the paper's scene, shorter), and
`make run` runs the Makefile's own `run` recipe (so a changed recipe is what is tested) while `make test` is this
suite and is not started again. A block whose first line is `# not run by tests/test_readme.py: REASON` is skipped
with that reason. Each file a block's comments name under runs/ must exist afterwards. (The ```python block is
tests/test_api.py's.)"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
N_POSES = 150
SKIP = re.compile(r"# not run by tests/test_readme\.py: (.+)")


def bash_blocks() -> list[str]:
    """The README's ```bash blocks, in order."""
    return re.findall(r"```bash\n(.*?)```", README.read_text(), re.S)


def make_recipe(target: str) -> list[str]:
    """The Makefile's recipe lines of `target`, with the venv's paths as plain command names."""
    lines = (ROOT / "Makefile").read_text().splitlines()
    start = lines.index(next(line for line in lines if re.match(rf"{target}:", line)))
    recipe = []
    for line in lines[start + 1:]:
        if not line.startswith("\t"):
            break
        recipe.append(line.strip().replace("$(VENV)/bin/", "").replace("$(PY)", "python"))
    return recipe


def script(block: str) -> str:
    """`block` as a bash script: stop at the first failing command; npslam and make as the module docstring says."""
    run = "; ".join(make_recipe("run"))
    return "\n".join([
        "set -euo pipefail",
        f'npslam() {{ case "$1" in simulate|run) command npslam "$@" --set simulate.n_poses={N_POSES} ;; '
        '*) command npslam "$@" ;; esac; }',
        f'make() {{ case "$1" in run) {run} ;; test) echo "make test: this suite, not started again" ;; '
        '*) echo "the README runs make $1, which tests/test_readme.py does not know" >&2; return 2 ;; esac; }',
        block,
    ])


def named_outputs(block: str) -> list[str]:
    """Files under runs/ that the block's comments name (`# runs/np/objects.ply: ...`)."""
    comments = " ".join(line.partition("#")[2] for line in block.splitlines() if "#" in line)
    return re.findall(r"\bruns/[\w./-]+\.\w+", comments)


BLOCKS = bash_blocks()


def test_the_readme_has_shell_commands():
    assert len(BLOCKS) >= 3 and any("npslam import" in b for b in BLOCKS) and any("make run" in b for b in BLOCKS)


@pytest.mark.parametrize("block", BLOCKS, ids=[b.strip().splitlines()[0][:40] for b in BLOCKS])
def test_readme_block_runs(block, tmp_path):
    skip = SKIP.match(block.strip().splitlines()[0])
    if skip:
        pytest.skip(skip.group(1))
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}", "COLUMNS": "120"}
    r = subprocess.run(["bash", "-c", script(block)], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, f"{block}\n--- stdout\n{r.stdout[-3000:]}\n--- stderr\n{r.stderr[-3000:]}"
    missing = [f for f in named_outputs(block) if not (tmp_path / f).exists()]
    assert not missing, missing
