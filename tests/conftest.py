"""Shared test helpers: the ``landscape`` command run in this process.

Starting ``landscape`` as a subprocess costs its imports (torch, numba, Rerun) every time; the
:func:`cli` fixture calls the same entry point, :func:`landscape.cli.main`, here instead and returns
what a subprocess would: its exit status, stdout and stderr (warnings and any escaped traceback
included, in order). Tests of what only a real process shows (the console script, signals, child
processes) still start one.
"""

from __future__ import annotations

import contextlib
import io
import subprocess
import traceback
import warnings
from collections.abc import Callable

import pytest


def run_landscape(*args) -> subprocess.CompletedProcess:
    """``landscape ARGS`` in this process, as :func:`subprocess.run` with ``capture_output`` reports it."""
    import landscape.cli

    argv = [str(a) for a in args]
    out, err = io.StringIO(), io.StringIO()

    def show(message, category, filename, lineno, file=None, line=None):
        err.write(warnings.formatwarning(message, category, filename, lineno, line))

    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
        warnings.simplefilter("default")
        warnings.showwarning = show
        try:
            code = landscape.cli.main(argv)
        except SystemExit as exc:  # argparse's usage errors
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except Exception:  # what the interpreter would print, and its status
            err.write(traceback.format_exc())
            code = 1
    return subprocess.CompletedProcess(["landscape", *argv], code, out.getvalue(), err.getvalue())


@pytest.fixture(scope="session")
def cli() -> Callable[..., subprocess.CompletedProcess]:
    """:func:`run_landscape`: ``cli("inspect", path).returncode`` and so on."""
    return run_landscape
