"""The cffi build of the kernel as the extension ``_visplan_kernel`` (run by ``pip install .``
through setup.py's ``cffi_modules``). The declarations below are the part of visplan_kernel.h
that Python calls; cffi's ``...`` lets the compiler lay out the structs from the header itself."""

import hashlib
from pathlib import Path

from cffi import FFI

HERE = Path(__file__).resolve().parent
SOURCES = ("visplan_kernel.c", "visplan_kernel.h")


def source_digest(folder: Path = HERE) -> str:
    """SHA-256 of the kernel's C source: the built extension carries it, so that a checkout whose
    source changed after the build is told to rebuild."""
    digest = hashlib.sha256()
    for name in SOURCES:
        digest.update((folder / name).read_bytes())
    return digest.hexdigest()


CDEF = """
typedef struct { ...; } vp_planner;
typedef struct {
    int32_t n_legs;
    int32_t leg_index;
    double segment_goal[4];
    int32_t more_segments;
    int32_t pending;
    double tol_pos_m, tol_yaw_rad, dt_s;
    int32_t max_halvings;
    int32_t guarded, guard_bound;
    int32_t skip_first_advance;
    int64_t guard_interventions;
    double clear_x, clear_y, clear_r;
    ...;
} vp_mission;
int vp_open(const void *blob, size_t n_bytes, vp_planner *out);
void vp_velocity(const vp_planner *pl, const double y[4], double w[4]);
void vp_velocity_batch(const vp_planner *pl, const double *Y, int64_t n, double *W);
void vp_guard(const vp_planner *pl, vp_mission *m, const double y[4], const double w[4], double out[4]);
int vp_admissible(const vp_planner *pl, const double y[4], double margin_m);
double vp_xi(const vp_planner *pl, const double y[4]);
void vp_reset_guard(vp_mission *m);
int vp_run(const vp_planner *const *legs, const double *advance_depth, const vp_planner *target, vp_mission *m,
           double y[4], int32_t max_steps, double *states, double *inputs, double *step_s, int32_t *steps_done);
int64_t vp_fill_buckets(const double *seg, int32_t n_seg, double origin_x, double origin_y, double cell_m,
                        int32_t ni, int32_t nj, double range_m, int32_t *bucket_start, int32_t *bucket_items,
                        double *cell_min, int32_t *cursor);
double vp_bench_steps(const vp_planner *pl, const double *Y, int64_t n, int32_t repeats);
#define VP_MAGIC ...
#define VP_VERSION ...
#define VP_MAX_POIS ...
#define VP_N_PARAMS ...
#define VP_EXIT_FINISHED ...
#define VP_EXIT_STEPS ...
#define VP_EXIT_SEGMENT_GOAL ...
#define VP_EXIT_SWITCH_CHECK ...
static const char VP_SOURCE_SHA256[];
"""

ffibuilder = FFI()
ffibuilder.cdef(CDEF)
ffibuilder.set_source(
    "_visplan_kernel",
    f'#include "visplan_kernel.h"\nstatic const char VP_SOURCE_SHA256[] = "{source_digest()}";\n',
    # setuptools takes paths relative to setup.py's folder, the repository's root.
    sources=["csrc/visplan_kernel.c"],
    include_dirs=["csrc"],
    # The same IEEE operations in the same order as the Python reference: no fused multiply-adds.
    extra_compile_args=["-std=c99", "-O2", "-ffp-contract=off"],
    define_macros=[("VP_HOST_CLOCK", "1"), ("_POSIX_C_SOURCE", "200809L")],
)

if __name__ == "__main__":
    ffibuilder.compile(verbose=True)
