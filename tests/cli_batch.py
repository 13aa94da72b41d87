"""Run many console-script invocations in ONE interpreter, each as its console script would run it: the script's
entry-point function with ``sys.argv`` set, its own environment variables and working folder, stdout / stderr
captured, the exit status taken from SystemExit (or 1 and the traceback for any other exception).

    python -m tests.cli_batch CASES.json RESULTS.json

CASES.json: a list of {"prog": "ns-train", "args": [...], "env": {...}, "cwd": "..."}. Used by the bad-input suite:
a start-up failure costs well under a second once nerfstudio is imported (~20 s per fresh process on 2 cores).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import traceback
from importlib.metadata import entry_points
from pathlib import Path

from nerfstudio.configs import base_config  # noqa: F401 - first: nerfstudio's writer and configs import each other
from nerfstudio.utils import writer


def _entry(prog: str):
    (point,) = [e for e in entry_points(group="console_scripts") if e.name == prog]
    return point.load()


def run_case(case: dict) -> dict:
    prog, args = case["prog"], case["args"]
    saved_env, saved_cwd, saved_argv = dict(os.environ), os.getcwd(), sys.argv
    out, err = io.StringIO(), io.StringIO()
    code = 0
    try:
        os.environ.update(case.get("env", {}))
        if case.get("cwd"):
            os.chdir(case["cwd"])
        sys.argv = [str(Path(sys.executable).parent / prog), *args]
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                result = _entry(prog)()
                code = result if isinstance(result, int) else 0
            except SystemExit as stop:
                code = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
            except BaseException:  # noqa: BLE001 - what the console script would print before exiting 1
                traceback.print_exc()
                code = 1
    finally:
        writer.EVENT_WRITERS.clear()  # nerfstudio's module-level writers of a case that got that far
        sys.argv = saved_argv
        os.chdir(saved_cwd)
        os.environ.clear()
        os.environ.update(saved_env)
    return {"returncode": code, "stdout": out.getvalue(), "stderr": err.getvalue()}


def main() -> int:
    cases_path, results_path = map(Path, sys.argv[1:3])
    sys.argv[0] = str(Path(sys.executable).parent / "ns-train")  # the process is one of our entry points
    import dualdiff3d_ns  # noqa: F401 - installs the entry points' warning filter, as the scripts do

    cases = json.loads(cases_path.read_text())
    results = [run_case(case) for case in cases]
    results_path.write_text(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
