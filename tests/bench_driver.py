"""Run bench scripts in smoke mode one after another in this one interpreter (used by test_bench_smoke.py).

Usage: python tests/bench_driver.py RESULTS.json SCRIPT [SCRIPT ...]

Each script runs as ``__main__`` with ``--smoke`` (``runpy``), its output captured; the working folder and the
torch thread count are restored after it. One interpreter pays for importing torch and Lightning once instead
of once per script. RESULTS.json maps each script's name to its exit status and the tail of its output.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import runpy
import sys
import traceback
from pathlib import Path


def run_one(script: Path) -> dict:
    out, err, code = io.StringIO(), io.StringIO(), 0
    cwd, argv = os.getcwd(), sys.argv
    threads = sys.modules["torch"].get_num_threads() if "torch" in sys.modules else None
    sys.argv = [str(script), "--smoke"]
    sys.path.insert(0, str(script.parent))  # as for a script run by path: its folder's modules (bench/timing.py)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            runpy.run_path(str(script), run_name="__main__")
    except SystemExit as stop:
        code = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
        if not isinstance(stop.code, int | None):
            err.write(str(stop.code))
    except BaseException:  # a crashing script is this script's failure, not the driver's
        code = 1
        err.write(traceback.format_exc())
    finally:
        sys.argv = argv
        sys.path.remove(str(script.parent))
        os.chdir(cwd)
        if threads is not None:
            sys.modules["torch"].set_num_threads(threads)
    return {"returncode": code, "stdout": out.getvalue()[-2000:], "stderr": err.getvalue()[-3000:]}


def main() -> None:
    results_file, scripts = Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]]
    results = {script.name: run_one(script) for script in scripts}
    results_file.write_text(json.dumps(results))


if __name__ == "__main__":
    main()
