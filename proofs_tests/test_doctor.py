"""``shieldpis doctor`` and :func:`shieldpis.doctor.exact_math`: versions, the kernel in use, exact math."""

import os
import subprocess
import sys

import pytest

from shieldpis import doctor
from shieldpis.cli import main
from shieldpis.models import _ckernel

LINES = ("shieldpis ", "python:", "numpy:", "highway-env:", "gymnasium:", "python-fcl:", "osqp:", "cvxpy:",
         "hypothesis:", "blas:", "kernel:", "exact math:")


def test_doctor_prints_versions_kernel_and_exact_math_and_exits_0_when_exact(capsys):
    status = main(["doctor"])
    out = capsys.readouterr().out.splitlines()
    exact, reason = doctor.exact_math()
    assert status == (0 if exact else 1)
    for start in LINES:
        assert any(line.startswith(start) for line in out), (start, out)
    assert out[-1] == f"exact math: {'yes' if exact else 'no'}: {reason}"
    kernel, _ = doctor.kernel_in_use()
    assert f"kernel: {kernel} (" in "\n".join(out)
    if kernel == "compiled":
        assert any(line.endswith(_ckernel.EXACT_MATH_REASON) for line in out)
        assert any("self-check, both kernels" in line for line in out)
    assert any("self-check, highway-env" in line for line in out)


def test_exact_math_holds_on_this_build_with_both_kernels():
    """Where the kernel reproduces this machine's numpy (its loops and its BLAS's dot), every check passes
    and the reason says which kernel is exact (elsewhere this skips with the reason, as the parity tests)."""
    exact, reason = doctor.exact_math()
    if not exact:
        pytest.skip(f"exact math does not hold: {reason}")
    assert doctor.exact_math() == (True, f"the {doctor.kernel_in_use()[0]} kernel rounds as numpy and highway-env")
    found = {name: passed for name, passed, _ in doctor.checks()}
    assert all(found.values()), found


def test_doctor_exits_1_with_the_reason_when_exact_math_fails(monkeypatch, capsys):
    """A kernel that does not round as numpy (here: its dot products set to the other rounding) fails the
    self-check; the doctor says which check and exits 1."""
    if not _ckernel.available():
        pytest.skip("the compiled kernel is not built")
    monkeypatch.delenv("SHIELDPIS_KERNEL", raising=False)
    doctor._exact.cache_clear()
    _ckernel._LIB.shieldpis_set_dot(int(not _ckernel.DOT_FUSED))
    try:
        exact, reason = doctor.exact_math()
        status = main(["doctor"])
    finally:
        _ckernel._LIB.shieldpis_set_dot(int(_ckernel.DOT_FUSED))
        doctor._exact.cache_clear()
    out = capsys.readouterr().out
    assert not exact and status == 1
    assert "self-check, both kernels: the compiled and numpy kernels' 8-decision roll-out of the check scene is " \
           "not bit-identical" in reason
    assert "FAIL self-check, both kernels" in out
    assert out.splitlines()[-1] == f"exact math: no: {reason}"


def test_the_numpy_kernel_is_reported_when_asked_for(monkeypatch):
    monkeypatch.setenv("SHIELDPIS_KERNEL", "numpy")
    assert doctor.kernel_in_use() == ("numpy", "SHIELDPIS_KERNEL=numpy asks for the numpy models")
    exact, reason = doctor.exact_math()
    assert exact and reason == "the numpy kernel rounds as numpy and highway-env"
    assert [name for name, _, _ in doctor.checks()] == ["self-check, highway-env"]


def test_doctor_command_line_exit_status_and_lines():
    env = {**os.environ}
    env.pop("SHIELDPIS_KERNEL", None)
    proc = subprocess.run([sys.executable, "-m", "shieldpis.cli", "doctor"], capture_output=True, text=True,
                          timeout=300, env=env)
    exact = doctor._exact(None)[1]  # the default kernel's, as the command runs without SHIELDPIS_KERNEL
    assert proc.returncode == (0 if exact else 1), proc.stdout + proc.stderr
    assert proc.stderr == ""
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("shieldpis ") and lines[-1].startswith(f"exact math: {'yes' if exact else 'no'}: ")
    assert sum(line.startswith(("ok   ", "FAIL ")) for line in lines) == (3 if _ckernel.available() else 1)
