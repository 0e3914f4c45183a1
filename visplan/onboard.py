"""The kernel on the Crazyflie's processor: cross-compiled for the STM32F405 (Cortex-M4F, single
precision) and run in QEMU on recorded states, beside the host's float and double builds.

Needs Debian's ``gcc-arm-none-eabi``, ``libnewlib-arm-none-eabi`` and ``qemu-system-arm``, and the
repository's ``csrc/`` (a checkout: the C source is not installed with the package). The board is
QEMU's ``mps2-an386``, a Cortex-M4 with the same FPU; files and output go through semihosting.
docs/onboard.md says what this shows and what only the vehicle can.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from visplan.errors import VisplanError

CFLAGS_TARGET = ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-Os")
"""The Crazyflie's flags (its firmware builds with them), no heap, the float build."""

_COMMON = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off", "-DVP_REAL_FLOAT")

QEMU_ICOUNT_SHIFT = 3
"""QEMU's clock runs 2^3 ns per instruction; SysTick counts the 25 MHz clock of mps2-an386, so
one tick is 40 / 8 = 5 instructions (csrc/onboard/harness.c, VP_INSNS_PER_TICK)."""

QEMU_TIMEOUT_S = 120.0


def source_folder() -> Path:
    """The repository's ``csrc/`` beside the package, or :class:`VisplanError` without one."""
    from visplan.kernel import source_checkout

    folder = source_checkout()
    if not (folder / "visplan_kernel.c").is_file():
        raise VisplanError(f"the kernel's C source is not at {folder}: run from a checkout of the repository")
    return folder


def tools() -> dict[str, str]:
    """Paths of the cross-compiler, its ``size`` and QEMU; :class:`VisplanError` names the missing."""
    names = {"gcc": "arm-none-eabi-gcc", "size": "arm-none-eabi-size", "qemu": "qemu-system-arm", "host": "gcc"}
    found = {key: shutil.which(name) for key, name in names.items()}
    missing = [names[key] for key, path in found.items() if path is None]
    if missing:
        raise VisplanError(f"onboard build needs {', '.join(missing)} (Debian: gcc-arm-none-eabi "
                           "libnewlib-arm-none-eabi qemu-system-arm)")
    return {key: str(path) for key, path in found.items()}


def _run(args: list[str], cwd: Path, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    result = subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout_s, check=False)
    if result.returncode != 0:
        raise VisplanError(f"{Path(args[0]).name} failed ({result.returncode}): {(result.stderr or result.stdout).strip()[:400]}")
    return result


@dataclass
class TargetBuild:
    """The kernel built for the Cortex-M4F: its own code and data size, its functions' stack
    frames (gcc's -fstack-usage) and the QEMU harness."""

    elf: Path
    text_bytes: int
    data_bytes: int
    stack_frames: dict[str, int] = field(default_factory=dict)

    @property
    def worst_frame_chain_bytes(self) -> int:
        """The deepest call chain of the step, from the frames: vp_run -> vp_guard ->
        guard_admissible -> planar_clearance -> planar_admissible -> features_nearest (the
        static functions gcc inlines have no frame of their own)."""
        chain = ("vp_run", "vp_guard", "guard_admissible", "planar_clearance", "planar_admissible",
                 "radial_radius", "features_nearest", "vp_velocity", "modulated_planar", "yaw_window")
        return sum(self.stack_frames.get(name, 0) for name in chain)


def build_target(workdir: Path, dt_s: float) -> TargetBuild:
    """Cross-compile the kernel and the harness (``dt_s``: the guard's step)."""
    src = source_folder()
    tool = tools()
    workdir.mkdir(parents=True, exist_ok=True)
    flags = [*CFLAGS_TARGET, *_COMMON, f"-I{src}"]
    kernel_obj = workdir / "visplan_kernel.o"
    _run([tool["gcc"], *flags, "-fstack-usage", "-c", str(src / "visplan_kernel.c"), "-o", str(kernel_obj)], workdir)
    size = _run([tool["size"], str(kernel_obj)], workdir).stdout.splitlines()[-1].split()
    frames = {}
    for line in (workdir / "visplan_kernel.su").read_text().splitlines():
        parts = line.split("\t")
        if len(parts) >= 2:
            frames[parts[0].rsplit(":", 1)[-1]] = int(parts[1])
    elf = workdir / "harness.elf"
    _run([tool["gcc"], *flags, f"-DVP_DT_S={dt_s!r}", f"-DVP_INSNS_PER_TICK={40 // 2**QEMU_ICOUNT_SHIFT}",
          "--specs=rdimon.specs", "-Wl,--section-start=.vectors=0x0", "-Wl,-e,reset_handler",
          "-Wl,--defsym=__stack=0x20400000", str(src / "onboard" / "startup.c"), str(src / "onboard" / "harness.c"),
          str(kernel_obj), "-lm", "-o", str(elf)], workdir)
    return TargetBuild(elf, int(size[0]), int(size[1]) + int(size[2]), frames)


def build_host(workdir: Path, dt_s: float, real: str = "float") -> Path:
    """The same harness for this machine, in ``float`` or ``double``."""
    src = source_folder()
    workdir.mkdir(parents=True, exist_ok=True)
    exe = workdir / f"harness_{real}"
    flags = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off", f"-I{src}", f"-DVP_DT_S={dt_s!r}"]
    if real == "float":
        flags.append("-DVP_REAL_FLOAT")
    _run([tools()["host"], *flags, str(src / "onboard" / "harness.c"), str(src / "visplan_kernel.c"), "-lm",
          "-o", str(exe)], workdir)
    return exe


def _figures(stdout: str) -> dict[str, float]:
    return {m.group(1): float(m.group(2)) for m in re.finditer(r"^(\w+) (-?[\d.]+)$", stdout, re.MULTILINE)}


@dataclass
class HarnessRun:
    """What one harness run gave: ``field (N, 4)``, ``guarded (N, 4)`` and its printed figures."""

    field: np.ndarray
    guarded: np.ndarray
    figures: dict[str, float]


def _prepare(workdir: Path, blob: np.ndarray, states: np.ndarray, dtype) -> None:
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "blob.bin").write_bytes(blob.tobytes())
    (workdir / "states.bin").write_bytes(np.ascontiguousarray(states, dtype=dtype).tobytes())


def _read(workdir: Path, stdout: str, dtype) -> HarnessRun:
    out = np.frombuffer((workdir / "out.bin").read_bytes(), dtype=dtype).reshape(-1, 8).astype(float)
    return HarnessRun(out[:, :4], out[:, 4:], _figures(stdout))


def run_qemu(build: TargetBuild, blob: np.ndarray, states: np.ndarray, workdir: Path) -> HarnessRun:
    """The target build in QEMU on ``states (N, 4)`` with the float32 ``blob``."""
    _prepare(workdir, blob, states, np.float32)
    result = _run([tools()["qemu"], "-M", "mps2-an386", "-nographic", "-monitor", "none", "-serial", "none",
                   "-semihosting-config", "enable=on,target=native", "-icount", f"shift={QEMU_ICOUNT_SHIFT}",
                   "-kernel", str(build.elf)], workdir, QEMU_TIMEOUT_S)
    return _read(workdir, result.stdout, np.float32)


def run_host(exe: Path, blob: np.ndarray, states: np.ndarray, workdir: Path, real: str = "float") -> HarnessRun:
    """A host build of the harness on the same input."""
    dtype = np.float32 if real == "float" else np.float64
    _prepare(workdir, blob, states, dtype)
    result = _run([str(exe)], workdir)
    return _read(workdir, result.stdout, dtype)


@dataclass
class OnboardCheck:
    """The kernel on recorded states of a bundled plan in three builds."""

    scenario: str
    states: np.ndarray
    blob_bytes: int
    build: TargetBuild
    qemu: HarnessRun
    host_float: HarnessRun
    double: np.ndarray
    """The host's double kernel (the extension) on the same states, ``(N, 4)``."""
    bounds: np.ndarray

    def worst(self, a: np.ndarray, b: np.ndarray) -> float:
        """Largest difference of two inputs as a share of the input bounds."""
        return float(np.max(np.abs(a - b) / self.bounds))


def check(scenario: str = "default", n_states: int = 1000, workdir: Path | None = None) -> OnboardCheck:
    """Record ``n_states`` states of the bundled plan's flight (its own, then moved off it at
    random), and run the kernel on them in QEMU, in the host's float build and in double."""
    import tempfile

    from visplan import kernel
    from visplan.fields.cvf import SceneGeometry
    from visplan.scenario import load_bundled_scenario
    from visplan.simulate import simulate

    module = kernel.extension("c")
    if module is None:
        raise VisplanError("the onboard check compares with the host's C kernel, which is not built")
    scn = load_bundled_scenario(scenario)
    scene = SceneGeometry(scn)
    traj = simulate(scn, scene=scene)
    planner = next(iter(scene._planners.values()))
    rng = np.random.default_rng(0)
    states = traj.state
    extra = max(0, n_states - len(states))
    moved = states[rng.integers(0, len(states), extra)] + rng.normal(0.0, 1.0, (extra, 4)) * (0.05, 0.05, 0.03, 0.05)
    states = np.vstack([states, moved])[:n_states]
    states = np.array([planner._state(y) for y in states])
    blob32 = kernel.planner_blob(planner, module, np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(workdir) if workdir is not None else Path(tmp)
        dt = float(scn.planner.dt)
        build = build_target(root / "target", dt)
        qemu = run_qemu(build, blob32, states, root / "qemu")
        host = run_host(build_host(root / "host", dt), blob32, states, root / "host")
    # The double build computes on the float32-rounded states, so that only the arithmetic differs.
    states32 = states.astype(np.float32).astype(np.float64)
    double = planner.kernel(module).velocity_batch(states32)
    return OnboardCheck(scenario, states32, len(blob32), build, qemu, host, double, np.asarray(planner.bounds))


def available() -> str | None:
    """``None`` when the onboard check can run here, else why not."""
    try:
        source_folder()
        tools()
    except VisplanError as err:
        return err.message
    return None if os.environ.get("VISPLAN_KERNEL", "c") != "python" else "VISPLAN_KERNEL=python"
