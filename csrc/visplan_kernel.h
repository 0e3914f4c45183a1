/* The control vector field's per-step kernel: the field, its guard and a leg chain's flight.
 *
 * One C99 source for the host (vp_real = double, built by `pip install .` as the extension
 * `_visplan_kernel`) and the Crazyflie's STM32F405 (vp_real = float, -DVP_REAL_FLOAT). The
 * kernel reads one planner at a time from a blob that Python packs once per planner
 * (visplan/kernel.py): every array the step needs, flat, with offsets into two pools. Nothing
 * here allocates memory or keeps state between calls but what the caller hands it.
 *
 * The reference is the Python field (visplan/fields/); each function below names the Python
 * function it mirrors, and computes the same arithmetic in the same order, so that the double
 * build agrees with it to rounding.
 */
#ifndef VISPLAN_KERNEL_H
#define VISPLAN_KERNEL_H

#include <stddef.h>
#include <stdint.h>

#ifdef VP_REAL_FLOAT
typedef float vp_real;
#else
typedef double vp_real;
#endif

#define VP_MAGIC 0x314B5056 /* "VPK1" */
#define VP_VERSION 2
#define VP_MAX_POIS 16
#define VP_N_PARAMS 32

/* Error codes (negative) and the reasons a flight stops (positive). */
#define VP_OK 0
#define VP_ERR_BLOB (-1)
#define VP_ERR_ARG (-2)
#define VP_EXIT_FINISHED 1
#define VP_EXIT_STEPS 2
#define VP_EXIT_SEGMENT_GOAL 3
#define VP_EXIT_SWITCH_CHECK 4

/* Nearest-boundary queries on a union of polygons (visplan.geometry.BoundaryFeatures):
 * segments (ax, ay, bx, by, nx, ny, pseudo-normal at a (2), at b (2)), normals into the
 * excluded side; a grid of buckets in CSR form, cell (i, j) at i * nj + j, its indices in 16
 * bits where they fit (index_bytes 2) or 32 (4). */
typedef struct {
    int32_t n_seg;
    const vp_real *seg;
    int32_t ni, nj;
    int32_t index_bytes;
    const void *bucket_start;
    const void *bucket_items;
    vp_real origin_x, origin_y, cell_m, range_m;
} vp_features;

/* A PoI's radial function (visplan.geometry.RadialFunction): rows (start, end, ax, ay, bx, by)
 * sorted by start, edges relative to the PoI; the boundary segments (ax, ay, ex, ey) that
 * bound the ray test, in world coordinates. */
typedef struct {
    int32_t n_rows;
    const vp_real *rows;
    int32_t n_bseg;
    const vp_real *bseg;
    int32_t star;
} vp_radial;

/* One planner (visplan.fields.cvf.Planner): decoded by vp_open into pointers into its blob. */
typedef struct {
    int32_t n_pois;
    const vp_real *pois; /* watched PoIs, (x, y, z) each */
    vp_radial radial[VP_MAX_POIS];
    int32_t has_shadow[VP_MAX_POIS];
    vp_features shadow[VP_MAX_POIS];
    int32_t n_pairs;
    const vp_real *pairs; /* (m_x, m_y, D) of PoIs at different heights */
    int32_t n_discs;
    const vp_real *discs; /* every PoI's (x, y): stand-off discs */
    int32_t on_poi;
    int32_t has_cell;
    vp_features cell; /* the modulation cell's boundary */
    int32_t n_rings;
    const int32_t *rings; /* (n_points, real offset) per ring of the cell's region */
    const vp_real *reals;
    vp_features obstacles;
    const vp_real *p; /* VP_N_PARAMS parameters, indices P_* in the source */
} vp_planner;

/* A chain of legs and the mission's per-step switching (visplan.mission.MissionController):
 * in/out state that the caller keeps between calls of vp_run. */
typedef struct {
    int32_t n_legs;
    int32_t leg_index;
    vp_real segment_goal[4];
    int32_t more_segments; /* a segment follows the current one */
    int32_t pending;       /* a PoI switch waits for a pose that sees both sets */
    vp_real tol_pos_m, tol_yaw_rad, dt_s;
    int32_t max_halvings;
    int32_t guarded, guard_bound;
    int32_t skip_first_advance; /* the caller did this step's switching itself */
    int64_t guard_interventions;
    vp_real clear_x, clear_y, clear_r; /* the guard's disc where the planar constraints hold */
} vp_mission;

int vp_open(const void *blob, size_t n_bytes, vp_planner *out);
void vp_velocity(const vp_planner *pl, const vp_real y[4], vp_real w[4]);
void vp_velocity_batch(const vp_planner *pl, const vp_real *Y, int64_t n, vp_real *W);
void vp_guard(const vp_planner *pl, vp_mission *m, const vp_real y[4], const vp_real w[4], vp_real out[4]);
int vp_admissible(const vp_planner *pl, const vp_real y[4], vp_real margin_m);
vp_real vp_xi(const vp_planner *pl, const vp_real y[4]);
void vp_reset_guard(vp_mission *m);
int vp_run(const vp_planner *const *legs, const vp_real *advance_depth, const vp_planner *target, vp_mission *m,
           vp_real y[4], int32_t max_steps, vp_real *states, vp_real *inputs, double *step_s, int32_t *steps_done);
int64_t vp_fill_buckets(const vp_real *seg, int32_t n_seg, vp_real origin_x, vp_real origin_y, vp_real cell_m,
                        int32_t ni, int32_t nj, vp_real range_m, int32_t *bucket_start, int32_t *bucket_items,
                        vp_real *cell_min, int32_t *cursor);
double vp_bench_steps(const vp_planner *pl, const vp_real *Y, int64_t n, int32_t repeats);

#endif
