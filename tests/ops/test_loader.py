"""The compiled-library loader: fallback to the references, and the reason it gives."""

from __future__ import annotations

import os
import subprocess
import sys
import types

import torch

import pillar_ext
from pillar_ext import _loader


def _run(code: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-W", "always", "-c", code],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        check=True,
    )


def test_force_reference_switches_every_op_to_the_references():
    code = (
        "import torch, pillar_ext, pillar_ext._loader as L\n"
        "assert not pillar_ext.has_compiled_ops()\n"
        "assert not any(any(v.values()) for v in L.KERNELS.values())\n"
        "o, a = pillar_ext.scatter_max(torch.ones(3, 2), torch.tensor([0, 0, 1]), 2)\n"
        "assert a.tolist() == [[0, 0], [2, 2]], a\n"
        "print(pillar_ext.compiled_ops_status())\n"
    )
    result = _run(code, PILLAR_EXT_FORCE_REFERENCE="1")
    assert "PILLAR_EXT_FORCE_REFERENCE" in result.stdout
    assert "RuntimeWarning" not in result.stderr  # asked for: no warning


def test_status_matches_loader_state():
    status = pillar_ext.compiled_ops_status()
    assert pillar_ext.has_compiled_ops() == _loader.LOADED
    assert status.startswith("compiled" if _loader.LOADED else "pure-torch")


def test_version_mismatch_is_refused(monkeypatch):
    # A library built against another torch must not be used, and the reason names both.
    fake = types.ModuleType("pillar_ext._C")
    fake.built_with_torch = "1.0.0"
    monkeypatch.setitem(sys.modules, "pillar_ext._C", fake)
    monkeypatch.delenv("PILLAR_EXT_FORCE_REFERENCE", raising=False)
    loaded, reason, _ = _loader._load()
    assert not loaded
    assert "1.0.0" in reason and torch.__version__ in reason


def test_missing_library_gives_reason(monkeypatch):
    monkeypatch.setitem(sys.modules, "pillar_ext._C", None)  # import fails
    monkeypatch.delenv("PILLAR_EXT_FORCE_REFERENCE", raising=False)
    loaded, reason, _ = _loader._load()
    assert not loaded and "could not be loaded" in reason
