"""Every ```python block of README.md and docs/*.md runs, so that no documented example rots.

The blocks of one file run in order in one namespace (a later block may use what an earlier one defined),
in a working directory that holds what the documented commands write, at the paths the docs use: the
demo's data ``runs/demo/data`` (``make demo``), the README's ``train`` run ``runs/tiny/best.pt`` and its
evaluation ``runs/eval``, the action-conditioned model ``runs/act/best.pt`` (docs/model_based.md's
``train --action-dim 2``), and a small copy of RiskBench's layout, ``RiskBench/`` and ``metadata/``
(docs/riskbench.md). Those are built once per session from small synthetic clips, with a few optimiser
steps, by the same library calls the commands make.

A block that cannot run here (it needs a GPU, a download or a copy of RiskBench) says so on the line
before its fence, ``<!-- not-run: why -->``; it is still compiled, and :data:`MAX_NOT_RUN` bounds how many
there are. docs/results/ holds measured pages, not examples, and is not read.
"""

from __future__ import annotations

import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from tests.data.test_riskbench import make_riskbench
from torchrl_riskworld.evaluation.__main__ import main as evaluation_main
from torchrl_riskworld.experiments import train as training
from torchrl_riskworld.runtime import intra_op_threads

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: How many blocks may be marked not-run in all: a handful, each with its reason.
MAX_NOT_RUN = 3

_FENCE = re.compile(r"^```python\s*$")
_NOT_RUN = re.compile(r"^<!--\s*not-run:\s*(?P<why>\S.*?)\s*-->\s*$")


@dataclass(frozen=True)
class Block:
    """One ```python block: its file, the line of its first statement (1-based) and its code."""

    path: Path
    line: int
    code: str
    not_run: str | None  # the reason given in <!-- not-run: ... -->, or None: it runs

    @property
    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"

    def compiled(self):
        # Padded with blank lines, so that a traceback's line numbers are the markdown file's.
        return compile("\n" * (self.line - 1) + self.code, str(self.path), "exec")


def python_blocks(path: Path) -> list[Block]:
    """The ```python blocks of a markdown file, in order, each with its not-run mark (if any)."""
    lines = path.read_text().splitlines()
    blocks, index = [], 0
    while index < len(lines):
        if not _FENCE.match(lines[index]):
            index += 1
            continue
        start = index + 1
        end = next((i for i in range(start, len(lines)) if lines[i].startswith("```")), None)
        assert end is not None, f"{path.name}:{index + 1}: a ```python block that never closes"
        previous = next((lines[i] for i in range(index - 1, -1, -1) if lines[i].strip()), "")
        mark = _NOT_RUN.match(previous.strip())
        blocks.append(Block(path, start + 1, "\n".join(lines[start:end]) + "\n", mark and mark["why"]))
        index = end + 1
    return blocks


def test_the_block_reader_takes_every_python_block_and_its_mark(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(
        "# Page\n\n```python\nx = 1\n```\n\n```bash\nls\n```\n\n<!-- not-run: needs CUDA -->\n"
        "```python\ny = x.cuda()\n```\n"
    )
    first, second = python_blocks(page)
    assert (first.line, first.code, first.not_run) == (4, "x = 1\n", None)
    assert (second.line, second.code, second.not_run) == (13, "y = x.cuda()\n", "needs CUDA")


def test_blocks_marked_not_run_are_few_say_why_and_compile():
    marked = [block for path in DOCUMENTS for block in python_blocks(path) if block.not_run]
    for block in marked:
        block.compiled()  # a syntax error fails here too
    listing = "\n".join(f"{block.where}: {block.not_run}" for block in marked)
    print(f"{len(marked)} documented block(s) not run:\n{listing}")
    assert len(marked) <= MAX_NOT_RUN, f"more than {MAX_NOT_RUN} blocks are not run:\n{listing}"


# --- what the documented commands write -----------------------------------------------------------------


def _train(data: Path, out: Path, *flags: str) -> Path:
    # The README's / docs' `train` command, cut to a few steps of small batches.
    argv = ["--data", str(data), "--out", str(out), "--preset", "tiny", "--epochs", "1", *flags]
    return training.main([*argv, "--max-steps", "3", "--batch-size", "4", "--no-progress", "--logger", ""])


@pytest.fixture(scope="session")
def documented_runs(rendered_dataset, trained_checkpoint, tmp_path_factory) -> Path:
    """A directory holding ``runs/`` as the README's and the docs' commands leave it (module docstring)."""
    root = tmp_path_factory.mktemp("documented")
    runs = root / "runs"
    data = runs / "demo" / "data"
    shutil.copytree(rendered_dataset, data)
    (runs / "tiny").mkdir()
    shutil.copy(trained_checkpoint, runs / "tiny" / "best.pt")
    torch.manual_seed(0)
    _train(data, runs / "act", "--action-dim", "2")
    argv = ["--checkpoint", str(runs / "tiny" / "best.pt"), "--data", str(data), "--split", "test"]
    assert evaluation_main([*argv, "--out", str(runs / "eval")]) == 0
    make_riskbench(root)
    return root


@pytest.mark.slow
@pytest.mark.parametrize(
    "path",
    [path for path in DOCUMENTS if any(not block.not_run for block in python_blocks(path))],
    ids=lambda path: str(path.relative_to(ROOT)),
)
def test_every_python_block_of_the_page_runs(path, documented_runs, tmp_path, monkeypatch):
    blocks = [block for block in python_blocks(path) if not block.not_run]
    workspace = tmp_path / "workspace"
    shutil.copytree(documented_runs, workspace)
    monkeypatch.chdir(workspace)
    namespace: dict = {"__name__": "__doc_example__"}
    torch.manual_seed(0)
    # One thread: the examples' models are tiny, and on a busy machine a second one makes every op wait.
    with intra_op_threads(1):
        for block in blocks:
            try:
                exec(block.compiled(), namespace)
            except Exception as error:
                where = f"the block at {block.where} fails: {type(error).__name__}: {error}"
                raise AssertionError(where) from error
