"""Keep notebooks/*.ipynb in step with their jupytext sources, and execute them.

The percent-format ``notebooks/NN_topic.py`` files are the source of truth; the ``.ipynb``
beside each is generated from it, without outputs.

    python tools/sync_notebooks.py            # regenerate every .ipynb from its .py
    python tools/sync_notebooks.py --check    # exit 1 if an .ipynb is missing or stale
    python tools/sync_notebooks.py --execute  # run each notebook in a kernel (nbclient);
                                              # exit 1 on the first error
    python tools/sync_notebooks.py --execute --save-executed DIR   # ... and keep the
                                              # executed copies (with outputs) in DIR

Names may be given to restrict any mode: ``python tools/sync_notebooks.py --execute 02``.
Execution runs in ``notebooks/`` with the caller's environment (set
JGRANULAR_NOTEBOOK_SCALE=small for CI sizes, MPLBACKEND=Agg when headless), with this
checkout put first on PYTHONPATH so the notebooks test this tree's ``jgranular``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jupytext
import nbformat

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ROOT / "notebooks"


def sources(names):
    paths = sorted(NOTEBOOKS.glob("[0-9][0-9]_*.py"))
    if names:
        paths = [p for p in paths if any(p.stem.startswith(n) or p.name == n for n in names)]
        if not paths:
            sys.exit(f"no notebook matches {names}")
    return paths


def render(py):
    """The .ipynb text generated from ``py``: no outputs, no execution counts, and cell ids
    numbered in order (nbformat would draw random ones, and --check could never pass)."""
    nb = jupytext.read(py)
    for k, cell in enumerate(nb.cells):
        cell.id = f"cell-{k:02d}"
        if cell.cell_type == "code":
            cell.outputs = []
            cell.execution_count = None
        cell.metadata.pop("execution", None)
    return jupytext.writes(nb, fmt="ipynb")


def sync(paths, check):
    stale = []
    for py in paths:
        target = py.with_suffix(".ipynb")
        text = render(py)
        current = target.read_text(encoding="utf-8") if target.exists() else None
        if current == text:
            continue
        if check:
            stale.append(target.relative_to(ROOT))
        else:
            target.write_text(text, encoding="utf-8")
            print(f"wrote {target.relative_to(ROOT)}")
    if stale:
        print("stale or missing (run `python tools/sync_notebooks.py`):", *stale, sep="\n  ")
        return 1
    return 0


def execute(paths, timeout, save_dir):
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    # the kernel inherits this environment: make it import this checkout's jgranular, not
    # whatever is installed (a relative PYTHONPATH would resolve inside notebooks/)
    entries = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [str(Path(p).resolve())
                                                               for p in entries])
    failed = 0
    for py in paths:
        nb = jupytext.read(py)
        client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                                resources={"metadata": {"path": str(NOTEBOOKS)}})
        start = time.perf_counter()
        try:
            client.execute()
            status = "ok"
        except CellExecutionError as e:
            status = "FAILED"
            failed += 1
            print(str(e)[-3000:], file=sys.stderr)
        print(f"{status:6s} {py.name:32s} {time.perf_counter() - start:6.1f} s", flush=True)
        if save_dir is not None:
            save_dir.mkdir(parents=True, exist_ok=True)
            nbformat.write(nb, save_dir / py.with_suffix(".ipynb").name)
        if failed:
            return 1
    return 0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="notebook names or number prefixes")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true", help="fail if an .ipynb is stale")
    mode.add_argument("--execute", action="store_true", help="run the notebooks (nbclient)")
    parser.add_argument("--timeout", type=int, default=600, help="seconds per cell")
    parser.add_argument("--save-executed", type=Path, default=None, metavar="DIR",
                        help="with --execute: write the executed notebooks to DIR")
    args = parser.parse_args(argv)
    paths = sources(args.names)
    if args.execute:
        return execute(paths, args.timeout, args.save_executed)
    return sync(paths, args.check)


if __name__ == "__main__":
    sys.exit(main())
