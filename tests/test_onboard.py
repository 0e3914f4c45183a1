"""The kernel built for the Crazyflie's STM32F405 and run in QEMU (visplan/onboard.py): it agrees
with the host's float build and, within float accuracy, with the double build, on 1,000 recorded
states of the default plan; it fits the processor."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from visplan import onboard

FLOAT_BUILDS_TOL = 1e-5
"""QEMU's build against the host's float build, as a share of each input's bound: the two run the
same float arithmetic with different libm (newlib's, glibc's)."""

DOUBLE_TOL = 1e-4
"""The float builds against the double one, as a share of each input's bound (float's 24-bit
mantissa through a few dozen operations and the field's gains)."""


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    why = onboard.available()
    if why is not None:
        if os.environ.get("CI"):
            pytest.fail(f"CI installs the cross-compiler and QEMU: {why}")
        pytest.skip(why)
    return onboard.check("default", 1000, tmp_path_factory.mktemp("onboard"))


def test_qemu_runs_a_thousand_recorded_states(result):
    assert result.qemu.figures["states"] == 1000 and result.qemu.figures["real_bytes"] == 4
    assert np.all(np.isfinite(result.qemu.field)) and np.any(result.qemu.field != 0.0)


def test_qemu_agrees_with_the_host_float_build(result):
    assert result.worst(result.qemu.field, result.host_float.field) <= FLOAT_BUILDS_TOL
    assert result.worst(result.qemu.guarded, result.host_float.guarded) <= FLOAT_BUILDS_TOL
    assert result.qemu.figures["guard_interventions"] == result.host_float.figures["guard_interventions"]


def test_the_float_build_agrees_with_the_double_one_within_float_accuracy(result):
    assert result.worst(result.qemu.field, result.double) <= DOUBLE_TOL
    assert result.worst(result.host_float.field, result.double) <= DOUBLE_TOL


def test_the_kernel_fits_the_crazyflie(result):
    """Code and stack against the STM32F405's 1 MB flash and 192 kB RAM shared with the firmware:
    the kernel's own code under 16 kB, no static data, a step's stack under 1 kB."""
    assert result.build.text_bytes < 16 * 1024
    assert result.build.data_bytes == 0
    assert 0 < result.qemu.figures["stack_bytes"] < 1024
    assert result.build.worst_frame_chain_bytes < 1024
    assert 0 < result.qemu.figures["field_instructions_mean"] <= result.qemu.figures["field_instructions_max"]


def test_the_crazyflie_app_compiles_for_the_stm32f405(result, tmp_path):
    """The app layer (csrc/crazyflie) against declarations written from the firmware's headers
    (tests/firmware_stubs): the firmware cannot be built here."""
    root = Path(__file__).resolve().parent.parent
    tool = onboard.tools()
    for name in ("app_visplan.c", "visplan_kernel.c"):
        subprocess.run(
            [tool["gcc"], *onboard.CFLAGS_TARGET, "-std=c99", "-Wall", "-Wextra", "-Werror", "-DVP_REAL_FLOAT",
             f"-I{root / 'csrc'}", f"-I{root / 'tests' / 'firmware_stubs'}", "-c",
             str(root / "csrc" / "crazyflie" / "src" / name), "-o", str(tmp_path / f"{name}.o")],
            check=True, capture_output=True,
        )
