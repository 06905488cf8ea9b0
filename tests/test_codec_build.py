"""The codec's compiled fast path is built wherever it can be (outside test_fastcodec.py, whose tests all skip when
the extension is missing: there this check could never fail)."""

from __future__ import annotations

import shutil
import sysconfig
from pathlib import Path

import pytest

from protocol import codec


def test_compiled_codec_is_built_where_a_compiler_is():
    """An optional extension that silently failed to build would leave every role on the slow path."""
    has_compiler = shutil.which("cc") or shutil.which("gcc")
    has_headers = (Path(sysconfig.get_paths()["include"]) / "Python.h").exists()
    if not (has_compiler and has_headers):
        pytest.skip("no C compiler or no Python headers here: the codec runs its pure-Python path")
    assert codec._fastcodec is not None, "protocol/_fastcodec.c did not build: run `pip install -e . -v` to see why"
