/* The control vector field's per-step kernel (see visplan_kernel.h and docs/kernel.md). */
#include "visplan_kernel.h"

#include <math.h>
#include <string.h>

#ifdef VP_HOST_CLOCK
#include <time.h>
#endif

#ifdef VP_REAL_FLOAT
#define R(x) x##f
#define VP_TINY 1e-30f
#define SQRT sqrtf
#define HYPOT hypotf
#define ATAN2 atan2f
#define SIN sinf
#define COS cosf
#define ACOS acosf
#define FMOD fmodf
#define FABS fabsf
#define FLOOR floorf
#define CEIL ceilf
#else
#define R(x) x
#define VP_TINY 1e-300
#define SQRT sqrt
#define HYPOT hypot
#define ATAN2 atan2
#define SIN sin
#define COS cos
#define ACOS acos
#define FMOD fmod
#define FABS fabs
#define FLOOR floor
#define CEIL ceil
#endif

#define VP_PI R(3.14159265358979323846)
#define VP_INF ((vp_real)INFINITY)

/* Parameters of a planner, in the order visplan/kernel.py packs them. */
enum {
    P_GOAL = 0, P_HALF_FOV_H = 4, P_TAN_H, P_TAN_V, P_BOUNDS, P_WS_MIN = 11, P_WS_MAX = 14,
    P_STANDOFF = 17, P_VEHICLE_RADIUS, P_RANGE, P_DISC_RADIUS, P_GAIN, P_DELTA, P_EPS_Z, P_RESTORE,
    P_TIE_BREAK, P_MU, P_CHI, P_XI_GOAL, P_TRACKING, P_REF_X, P_REF_Y
};

/* visplan.fields.cvf: _MIN_REFERENCE_SINE, _GUARD_TOL_M, _BOUND_ROUNDING_M; modulation._MIN_SINE. */
#define MIN_REFERENCE_SINE R(0.05)
#define GUARD_TOL_M R(1e-7)
#define BOUND_ROUNDING_M R(1e-9)
#define MIN_SINE R(0.008)

static vp_real max2(vp_real a, vp_real b) { return b > a ? b : a; } /* Python's max(a, b) */
static vp_real min2(vp_real a, vp_real b) { return b < a ? b : a; } /* Python's min(a, b) */

/* horizontal.wrap_angle */
static vp_real wrap_angle(vp_real angle) {
    vp_real wrapped = FMOD(angle + VP_PI, R(2.0) * VP_PI);
    if (wrapped <= R(0.0)) wrapped += R(2.0) * VP_PI;
    return wrapped - VP_PI;
}

/* ------------------------------------------------------------------ nearest boundary */

/* Entry k of a bucket array stored in 16 or 32 bits. */
static int32_t bucket_index(const vp_features *f, const void *array, int64_t k) {
    return f->index_bytes == 2 ? (int32_t)((const uint16_t *)array)[k] : ((const int32_t *)array)[k];
}

/* BoundaryFeatures._cell along one axis: int() truncates toward zero, then the index is clamped
 * to the grid; compared before the cast, so that no value (a corrupt blob's) overflows it. */
static int32_t grid_index(vp_real v, vp_real origin, vp_real cell_m, int32_t n) {
    vp_real q = (v - origin) / cell_m;
    if (!(q >= R(0.0))) return 0;
    if (q >= (vp_real)(n - 1)) return n - 1;
    return (int32_t)q;
}

/* BoundaryFeatures.nearest: 1 and the signed distance (positive on the free side) and outward
 * normal of the nearest boundary within range, 0 beyond it. */
static int features_nearest(const vp_features *f, vp_real x, vp_real y, vp_real *d_out, vp_real *nx_out,
                            vp_real *ny_out) {
    int32_t cell = grid_index(x, f->origin_x, f->cell_m, f->ni) * f->nj + grid_index(y, f->origin_y, f->cell_m, f->nj);
    vp_real best_d2 = VP_INF, best_cx = 0, best_cy = 0, best_t = 0;
    int32_t best = -1;
    int32_t end = bucket_index(f, f->bucket_start, cell + 1);
    for (int32_t k = bucket_index(f, f->bucket_start, cell); k < end; k++) {
        int32_t s = bucket_index(f, f->bucket_items, k);
        const vp_real *row = f->seg + 10 * s;
        vp_real ax = row[0], ay = row[1], ex = row[2] - ax, ey = row[3] - ay;
        vp_real len2 = ex * ex + ey * ey;
        vp_real t = ((x - ax) * ex + (y - ay) * ey) / len2;
        t = t < R(0.0) ? R(0.0) : (t > R(1.0) ? R(1.0) : t);
        vp_real cx = ax + t * ex, cy = ay + t * ey;
        vp_real d2 = (x - cx) * (x - cx) + (y - cy) * (y - cy);
        if (d2 < best_d2) {
            best_d2 = d2;
            best = s;
            best_cx = cx;
            best_cy = cy;
            best_t = t;
        }
    }
    if (best < 0) return 0;
    const vp_real *row = f->seg + 10 * best;
    vp_real d = SQRT(best_d2), signed_d, nx, ny;
    if ((R(0.0) < best_t && best_t < R(1.0)) || d <= R(1e-12)) {
        nx = row[4];
        ny = row[5];
        signed_d = -((x - best_cx) * nx + (y - best_cy) * ny);
    } else {
        vp_real px = best_t == R(0.0) ? row[6] : row[8];
        vp_real py = best_t == R(0.0) ? row[7] : row[9];
        int inside = (x - best_cx) * px + (y - best_cy) * py > R(0.0);
        nx = inside ? (x - best_cx) / d : (best_cx - x) / d;
        ny = inside ? (y - best_cy) / d : (best_cy - y) / d;
        signed_d = inside ? -d : d;
    }
    if (signed_d >= f->range_m) return 0;
    *d_out = signed_d;
    *nx_out = nx;
    *ny_out = ny;
    return 1;
}

/* geometry._point_segment_distance, squared, to one segment (ax, ay, ex, ey). */
static vp_real segment_d2(vp_real px, vp_real py, vp_real ax, vp_real ay, vp_real ex, vp_real ey) {
    vp_real e2 = ex * ex + ey * ey;
    if (e2 < VP_TINY) e2 = VP_TINY;
    vp_real t = ((px - ax) * ex + (py - ay) * ey) / e2;
    t = t < R(0.0) ? R(0.0) : (t > R(1.0) ? R(1.0) : t);
    vp_real dx = px - (ax + t * ex), dy = py - (ay + t * ey);
    return dx * dx + dy * dy;
}

/* BoundaryFeatures.boundary_distance: unsigned distance to every segment (inf without any). */
static vp_real features_boundary_distance(const vp_features *f, vp_real x, vp_real y) {
    if (f->n_seg == 0) return VP_INF;
    vp_real best = VP_INF;
    for (int32_t s = 0; s < f->n_seg; s++) {
        const vp_real *row = f->seg + 10 * s;
        vp_real d2 = segment_d2(x, y, row[0], row[1], row[2] - row[0], row[3] - row[1]);
        if (d2 < best) best = d2;
    }
    return SQRT(best);
}

/* ------------------------------------------------------------------ radial function */

/* geometry._ray_hit */
static vp_real ray_hit(vp_real theta, const vp_real *e) {
    vp_real ux = COS(theta), uy = SIN(theta);
    vp_real ax = e[0], ay = e[1], ex = e[2] - ax, ey = e[3] - ay;
    vp_real denom = ux * ey - uy * ex;
    if (denom == R(0.0)) return HYPOT(ax, ay);
    return (ax * ey - ay * ex) / denom;
}

/* RadialFunction.radius */
static vp_real radial_radius(const vp_radial *r, vp_real theta_rad) {
    vp_real theta = ATAN2(SIN(theta_rad), COS(theta_rad));
    /* bisect_right over the rows' starts, less one. */
    int32_t lo = 0, hi = r->n_rows;
    while (lo < hi) {
        int32_t mid = (lo + hi) / 2;
        if (theta < r->rows[6 * mid]) hi = mid;
        else lo = mid + 1;
    }
    int32_t i = lo - 1;
    for (int32_t j = i; j >= i - 1; j--) {
        if (j < 0) continue;
        const vp_real *row = r->rows + 6 * j;
        if (row[0] - R(1e-12) <= theta && theta <= row[1] + R(1e-12)) return ray_hit(theta_rad, row + 2);
    }
    return R(0.0);
}

/* RadialFunction.boundary_distance */
static vp_real radial_boundary_distance(const vp_radial *r, vp_real x, vp_real y) {
    if (r->n_bseg == 0 || !r->star) return R(0.0);
    vp_real best = VP_INF;
    for (int32_t s = 0; s < r->n_bseg; s++) {
        const vp_real *b = r->bseg + 4 * s;
        vp_real d2 = segment_d2(x, y, b[0], b[1], b[2], b[3]);
        if (d2 < best) best = d2;
    }
    return SQRT(best);
}

/* ------------------------------------------------------------------ windows and bands */

typedef struct {
    vp_real f_lo, f_hi, g_lo[2], g_hi[2];
} window_t;

/* horizontal.yaw_window, then horizontal.joint_window */
static void yaw_window(const vp_planner *pl, vp_real x, vp_real y, vp_real psi, window_t *w) {
    vp_real half = pl->p[P_HALF_FOV_H];
    w->f_lo = -VP_INF;
    w->f_hi = VP_INF;
    w->g_lo[0] = w->g_lo[1] = w->g_hi[0] = w->g_hi[1] = R(0.0);
    for (int32_t l = 0; l < pl->n_pois; l++) {
        vp_real dx = pl->pois[3 * l] - x, dy = pl->pois[3 * l + 1] - y;
        vp_real r2 = dx * dx + dy * dy;
        vp_real beta = psi + wrap_angle(ATAN2(dy, dx) - psi);
        vp_real gx = dy / r2, gy = -dx / r2;
        if (beta - half > w->f_lo) {
            w->f_lo = beta - half;
            w->g_lo[0] = gx;
            w->g_lo[1] = gy;
        }
        if (beta + half < w->f_hi) {
            w->f_hi = beta + half;
            w->g_hi[0] = gx;
            w->g_hi[1] = gy;
        }
    }
    for (int32_t k = 0; k < pl->n_pairs; k++) {
        const vp_real *pair = pl->pairs + 3 * k;
        vp_real dx = pair[0] - x, dy = pair[1] - y;
        vp_real r2 = dx * dx + dy * dy;
        vp_real r = SQRT(r2);
        vp_real u = r > R(0.0) ? pair[2] / (R(2.0) * r) : VP_INF;
        if (u >= R(1.0)) {
            w->f_hi = w->f_lo;
            w->g_hi[0] = w->g_lo[0];
            w->g_hi[1] = w->g_lo[1];
            return;
        }
        vp_real gamma = psi + wrap_angle(ATAN2(dy, dx) - psi);
        vp_real half_pair = ACOS(u);
        vp_real gg0 = dy / r2, gg1 = -dx / r2;
        vp_real kk = -u / (r2 * SQRT(R(1.0) - u * u));
        vp_real gh0 = kk * dx, gh1 = kk * dy;
        if (gamma - half_pair > w->f_lo) {
            w->f_lo = gamma - half_pair;
            w->g_lo[0] = gg0 - gh0;
            w->g_lo[1] = gg1 - gh1;
        }
        if (gamma + half_pair < w->f_hi) {
            w->f_hi = gamma + half_pair;
            w->g_hi[0] = gg0 + gh0;
            w->g_hi[1] = gg1 + gh1;
        }
    }
}

/* vertical.height_band with the planner's floor and ceiling */
static void height_band(const vp_planner *pl, vp_real x, vp_real y, vp_real psi, vp_real *z_lo, vp_real *z_hi,
                        vp_real g_lo[3], vp_real g_hi[3]) {
    vp_real c = COS(psi), s = SIN(psi), tan_v = pl->p[P_TAN_V];
    *z_hi = pl->p[P_WS_MAX + 2];
    *z_lo = pl->p[P_WS_MIN + 2];
    g_lo[0] = g_lo[1] = g_lo[2] = g_hi[0] = g_hi[1] = g_hi[2] = R(0.0);
    for (int32_t l = 0; l < pl->n_pois; l++) {
        vp_real dx = pl->pois[3 * l] - x, dy = pl->pois[3 * l + 1] - y, z_l = pl->pois[3 * l + 2];
        vp_real zc = c * dx + s * dy;
        vp_real g0 = -c * tan_v, g1 = -s * tan_v, g2 = (c * dy - s * dx) * tan_v;
        vp_real upper = z_l + tan_v * zc, lower = z_l - tan_v * zc;
        if (upper < *z_hi) {
            *z_hi = upper;
            g_hi[0] = g0;
            g_hi[1] = g1;
            g_hi[2] = g2;
        }
        if (lower > *z_lo) {
            *z_lo = lower;
            g_lo[0] = -g0;
            g_lo[1] = -g1;
            g_lo[2] = -g2;
        }
    }
}

/* vertical.height_rate */
static vp_real height_rate(vp_real z, vp_real desired, vp_real z_lo, vp_real z_hi, vp_real rate_lo, vp_real rate_hi,
                           vp_real delta, vp_real eps_z, vp_real kappa) {
    vp_real m_hi = z_hi - z, m_lo = z - z_lo;
    vp_real cap_hi = m_hi < delta ? rate_hi + kappa * (m_hi - eps_z) : VP_INF;
    vp_real cap_lo = m_lo < delta ? rate_lo - kappa * (m_lo - eps_z) : -VP_INF;
    if (cap_lo > cap_hi) return R(0.5) * (rate_lo + rate_hi) + kappa * (R(0.5) * (z_lo + z_hi) - z);
    if (desired > cap_hi) return cap_hi;
    if (desired < cap_lo) return cap_lo;
    return desired;
}

/* horizontal.barrier_slope */
static vp_real barrier_slope(vp_real a, vp_real b, vp_real mu, vp_real chi) {
    vp_real u = a - b + R(1.0);
    vp_real u2 = u * u;
    vp_real den = u2 - (chi + R(1.0)) * (chi + R(1.0));
    if (den <= R(0.0)) return R(0.0);
    vp_real num = u2 - (mu + R(1.0)) * (mu + R(1.0));
    if (num >= R(0.0)) return R(0.0);
    vp_real ratio = num / den;
    return R(2.0) * ratio * (R(2.0) * u * ((mu + R(1.0)) * (mu + R(1.0)) - (chi + R(1.0)) * (chi + R(1.0))) / (den * den));
}

/* ------------------------------------------------------------------ modulation */

/* modulation.modulate */
static void modulate(vp_real *fx, vp_real *fy, vp_real distance_m, vp_real nx, vp_real ny, vp_real ex, vp_real ey,
                     vp_real range_m, vp_real tie_break) {
    if (distance_m >= range_m || *fx * nx + *fy * ny <= R(0.0)) return;
    vp_real w = distance_m <= R(0.0) ? R(1.0) : (R(1.0) - distance_m / range_m) * (R(1.0) - distance_m / range_m);
    vp_real tx = -ny, ty = nx;
    vp_real det = ex * ty - ey * tx;
    if (FABS(det) < MIN_SINE) det = det >= R(0.0) ? MIN_SINE : -MIN_SINE;
    vp_real a = (*fx * ty - *fy * tx) / det;
    vp_real b = (ex * *fy - ey * *fx) / det;
    if (tie_break > R(0.0)) {
        vp_real floor_b = tie_break * HYPOT(*fx, *fy);
        if (FABS(b) < floor_b) b = floor_b;
    }
    vp_real lam_r = R(1.0) - w, lam_t = R(1.0) + w;
    vp_real out_x = lam_r * a * ex + lam_t * b * tx;
    vp_real out_y = lam_r * a * ey + lam_t * b * ty;
    *fx = out_x;
    *fy = out_y;
}

/* Planner._modulated_planar with ModulationGeometry.boundary */
static void modulated_planar(const vp_planner *pl, vp_real x, vp_real y, vp_real *fx, vp_real *fy) {
    if (!pl->on_poi || !pl->has_cell) return;
    const vp_real *p = pl->p;
    vp_real d = 0, nx = 0, ny = 0, ex = 0, ey = 0;
    int hit = features_nearest(&pl->cell, x, y, &d, &nx, &ny);
    if (hit) {
        vp_real dx = x - p[P_REF_X], dy = y - p[P_REF_Y];
        vp_real r = HYPOT(dx, dy);
        if (r == R(0.0)) {
            hit = 0;
        } else {
            ex = dx / r;
            ey = dy / r;
            vp_real c = ex * nx + ey * ny;
            if (c < MIN_REFERENCE_SINE) {
                ex += (MIN_REFERENCE_SINE - c) * nx;
                ey += (MIN_REFERENCE_SINE - c) * ny;
                vp_real norm = HYPOT(ex, ey);
                ex = ex / norm;
                ey = ey / norm;
            }
        }
    }
    vp_real best = hit ? d : p[P_RANGE];
    int disc = 0;
    vp_real disc_x = 0, disc_y = 0;
    for (int32_t k = 0; k < pl->n_discs; k++) {
        vp_real dx = x - pl->discs[2 * k], dy = y - pl->discs[2 * k + 1];
        vp_real r = HYPOT(dx, dy);
        if (R(0.0) < r && r - p[P_DISC_RADIUS] < best) {
            best = r - p[P_DISC_RADIUS];
            disc = 1;
            disc_x = dx / r;
            disc_y = dy / r;
        }
    }
    if (disc) modulate(fx, fy, best, -disc_x, -disc_y, disc_x, disc_y, p[P_RANGE], p[P_TIE_BREAK]);
    else if (hit) modulate(fx, fy, d, nx, ny, ex, ey, p[P_RANGE], R(0.0));
}

/* ------------------------------------------------------------------ the field */

/* Planner._velocity */
void vp_velocity(const vp_planner *pl, const vp_real y[4], vp_real w[4]) {
    const vp_real *p = pl->p;
    vp_real x = y[0], yy = y[1], z = y[2], psi = y[3], k = p[P_GAIN];
    window_t win;
    yaw_window(pl, x, yy, psi, &win);
    vp_real width = win.f_hi - win.f_lo;
    if (width <= R(0.0)) {
        w[0] = w[1] = w[2] = w[3] = R(0.0);
        return;
    }
    vp_real xi = (psi - win.f_lo) / width;
    vp_real fx = k * (p[P_GOAL] - x), fy = k * (p[P_GOAL + 1] - yy);
    modulated_planar(pl, x, yy, &fx, &fy);
    vp_real mu = p[P_MU], chi = p[P_CHI];
    vp_real slope = barrier_slope(xi, R(0.0), mu, chi) - barrier_slope(R(1.0), xi, mu, chi);
    vp_real xi_rate = k * (p[P_XI_GOAL] - xi) - slope;
    vp_real gx = (R(1.0) - xi) * win.g_lo[0] + xi * win.g_hi[0];
    vp_real gy = (R(1.0) - xi) * win.g_lo[1] + xi * win.g_hi[1];
    vp_real yaw_rate = width * xi_rate + gx * fx + gy * fy;
    vp_real z_lo, z_hi, gz_lo[3], gz_hi[3];
    height_band(pl, x, yy, psi, &z_lo, &z_hi, gz_lo, gz_hi);
    vp_real rate_lo = gz_lo[0] * fx + gz_lo[1] * fy + gz_lo[2] * yaw_rate;
    vp_real rate_hi = gz_hi[0] * fx + gz_hi[1] * fy + gz_hi[2] * yaw_rate;
    vp_real z_rate = height_rate(z, k * (p[P_GOAL + 2] - z), z_lo, z_hi, rate_lo, rate_hi, p[P_DELTA], p[P_EPS_Z],
                                 p[P_RESTORE]);
    const vp_real *b = p + P_BOUNDS;
    vp_real scale = R(1.0);
    scale = max2(scale, FABS(fx) / b[0]);
    scale = max2(scale, FABS(fy) / b[1]);
    scale = max2(scale, FABS(z_rate) / b[2]);
    scale = max2(scale, FABS(yaw_rate) / b[3]);
    w[0] = fx / scale;
    w[1] = fy / scale;
    w[2] = z_rate / scale;
    w[3] = yaw_rate / scale;
}

void vp_velocity_batch(const vp_planner *pl, const vp_real *Y, int64_t n, vp_real *W) {
    for (int64_t i = 0; i < n; i++) vp_velocity(pl, Y + 4 * i, W + 4 * i);
}

/* Planner._xi_at */
vp_real vp_xi(const vp_planner *pl, const vp_real y[4]) {
    window_t win;
    yaw_window(pl, y[0], y[1], y[3], &win);
    return win.f_hi > win.f_lo ? (y[3] - win.f_lo) / (win.f_hi - win.f_lo) : (vp_real)NAN;
}

/* ------------------------------------------------------------------ admissibility */

/* Planner.pose_admissible: the workspace box and each watched PoI's field of view. */
static int pose_admissible(const vp_planner *pl, const vp_real y[4], vp_real margin_m) {
    const vp_real *lo = pl->p + P_WS_MIN, *hi = pl->p + P_WS_MAX;
    vp_real x = y[0], yy = y[1], z = y[2];
    vp_real ws = lo[0] - x;
    ws = max2(ws, x - hi[0]);
    ws = max2(ws, lo[1] - yy);
    ws = max2(ws, yy - hi[1]);
    ws = max2(ws, lo[2] - z);
    ws = max2(ws, z - hi[2]);
    if (ws > -margin_m) return 0;
    vp_real c = COS(y[3]), s = SIN(y[3]), tan_h = pl->p[P_TAN_H], tan_v = pl->p[P_TAN_V];
    for (int32_t l = 0; l < pl->n_pois; l++) {
        vp_real dx = pl->pois[3 * l] - x, dy = pl->pois[3 * l + 1] - yy, dz = pl->pois[3 * l + 2] - z;
        vp_real z_c = c * dx + s * dy, x_c = s * dx - c * dy;
        if (FABS(x_c) - tan_h * z_c > -margin_m) return 0;
        if (FABS(dz) - tan_v * z_c > -margin_m) return 0;
        if (-z_c > -margin_m) return 0;
    }
    return 1;
}

/* Planner._planar_margins, all of them held with margin_m to spare. */
static int planar_admissible(const vp_planner *pl, vp_real x, vp_real yy, vp_real margin_m) {
    const vp_real *p = pl->p;
    vp_real d, nx, ny;
    for (int32_t l = 0; l < pl->n_pois; l++) {
        vp_real dx = x - pl->pois[3 * l], dy = yy - pl->pois[3 * l + 1];
        vp_real r = HYPOT(dx, dy);
        if (r > R(0.0)) {
            vp_real occlusion = r - radial_radius(&pl->radial[l], ATAN2(dy, dx));
            if (pl->has_shadow[l] && features_nearest(&pl->shadow[l], x, yy, &d, &nx, &ny))
                occlusion = max2(occlusion, p[P_TRACKING] - d);
            if (occlusion > -margin_m) return 0;
        }
    }
    for (int32_t k = 0; k < pl->n_discs; k++) {
        if (p[P_STANDOFF] - HYPOT(x - pl->discs[2 * k], yy - pl->discs[2 * k + 1]) > -margin_m) return 0;
    }
    if (features_nearest(&pl->obstacles, x, yy, &d, &nx, &ny) && p[P_VEHICLE_RADIUS] - d > -margin_m) return 0;
    return 1;
}

int vp_admissible(const vp_planner *pl, const vp_real y[4], vp_real margin_m) {
    return pose_admissible(pl, y, margin_m) && planar_admissible(pl, y[0], y[1], margin_m);
}

/* Planner.planar_clearance: -1 where a planar constraint fails, else a distance within which
 * they all hold. */
static vp_real planar_clearance(const vp_planner *pl, vp_real x, vp_real yy, vp_real margin_m) {
    const vp_real *p = pl->p;
    if (!planar_admissible(pl, x, yy, margin_m)) return R(-1.0);
    if (pl->n_pois == 0) return R(0.0);
    vp_real cap = -margin_m - BOUND_ROUNDING_M;
    vp_real clearance = VP_INF;
    for (int32_t l = 0; l < pl->n_pois; l++) {
        if (x == pl->pois[3 * l] && yy == pl->pois[3 * l + 1]) return R(0.0);
        clearance = min2(clearance, cap + radial_boundary_distance(&pl->radial[l], x, yy));
        if (pl->has_shadow[l])
            clearance = min2(clearance, cap - p[P_TRACKING] + features_boundary_distance(&pl->shadow[l], x, yy));
    }
    for (int32_t k = 0; k < pl->n_discs; k++)
        clearance = min2(clearance, cap - p[P_STANDOFF] + HYPOT(x - pl->discs[2 * k], yy - pl->discs[2 * k + 1]));
    clearance = min2(clearance, cap - p[P_VEHICLE_RADIUS] + features_boundary_distance(&pl->obstacles, x, yy));
    return max2(R(0.0), clearance);
}

/* ------------------------------------------------------------------ the guard */

void vp_reset_guard(vp_mission *m) {
    m->clear_x = (vp_real)NAN;
    m->clear_y = (vp_real)NAN;
    m->clear_r = R(0.0);
}

/* CvfController._admissible */
static int guard_admissible(const vp_planner *pl, vp_mission *m, const vp_real y[4]) {
    if (!m->guard_bound) return vp_admissible(pl, y, GUARD_TOL_M);
    if (!pose_admissible(pl, y, GUARD_TOL_M)) return 0;
    if (HYPOT(y[0] - m->clear_x, y[1] - m->clear_y) <= m->clear_r) return 1;
    vp_real clearance = planar_clearance(pl, y[0], y[1], GUARD_TOL_M);
    if (clearance < R(0.0)) return 0;
    m->clear_x = y[0];
    m->clear_y = y[1];
    m->clear_r = clearance;
    return 1;
}

/* CvfController.guard: the largest w / 2^j whose step keeps the state admissible. */
void vp_guard(const vp_planner *pl, vp_mission *m, const vp_real y[4], const vp_real w[4], vp_real out[4]) {
    vp_real chi = pl->p[P_CHI], xi_now = R(0.0);
    int have_xi_now = 0;
    vp_real scale = R(1.0);
    for (int32_t j = 0; j <= m->max_halvings; j++, scale *= R(2.0)) {
        vp_real s = m->dt_s / scale;
        vp_real y_next[4] = {y[0] + w[0] * s, y[1] + w[1] * s, y[2] + w[2] * s, wrap_angle(y[3] + w[3] * s)};
        if (!guard_admissible(pl, m, y_next)) continue;
        vp_real xi_next = vp_xi(pl, y_next);
        int crosses = 0;
        if (!(chi < xi_next && xi_next < R(1.0) - chi)) {
            if (!have_xi_now) {
                xi_now = vp_xi(pl, y);
                have_xi_now = 1;
            }
            crosses = (xi_now > chi && chi >= xi_next) || (xi_now < R(1.0) - chi && R(1.0) - chi <= xi_next);
        }
        if (!crosses) {
            if (j) m->guard_interventions++;
            for (int i = 0; i < 4; i++) out[i] = w[i] / scale;
            return;
        }
    }
    m->guard_interventions++;
    out[0] = out[1] = out[2] = out[3] = R(0.0);
}

/* ------------------------------------------------------------------ the mission's switching */

/* ModulationGeometry.depth's sign beyond range: whether (x, y) lies in the cell's region
 * (even-odd over its rings). */
static int region_contains(const vp_planner *pl, vp_real x, vp_real y) {
    int inside = 0;
    for (int32_t k = 0; k < pl->n_rings; k++) {
        int32_t n = pl->rings[2 * k];
        const vp_real *pts = pl->reals + pl->rings[2 * k + 1];
        for (int32_t a = 0, b = n - 1; a < n; b = a++) {
            vp_real xa = pts[2 * a], ya = pts[2 * a + 1], xb = pts[2 * b], yb = pts[2 * b + 1];
            if ((ya > y) != (yb > y) && x < (xb - xa) * (y - ya) / (yb - ya) + xa) inside = !inside;
        }
    }
    return inside;
}

/* min(Planner.planner_margins(y).values()) > depth: the robot is inside this leg's cell. */
static int inside_cell(const vp_planner *pl, const vp_real y[4], vp_real depth) {
    vp_real d, nx, ny;
    if (pl->has_cell && features_nearest(&pl->cell, y[0], y[1], &d, &nx, &ny)) {
        if (!(d > depth)) return 0;
    } else if (!region_contains(pl, y[0], y[1]) || !(pl->p[P_RANGE] > depth)) {
        return 0;
    }
    if (pl->on_poi) {
        vp_real disc = VP_INF;
        for (int32_t k = 0; k < pl->n_discs; k++)
            disc = min2(disc, HYPOT(y[0] - pl->discs[2 * k], y[1] - pl->discs[2 * k + 1]));
        if (!(disc - pl->p[P_DISC_RADIUS] > depth)) return 0;
    }
    return 1;
}

/* mission.goal_reached */
static int goal_reached(const vp_mission *m, const vp_real y[4], const vp_real goal[4]) {
    vp_real dx = y[0] - goal[0], dy = y[1] - goal[1], dz = y[2] - goal[2];
    return SQRT(dx * dx + dy * dy + dz * dz) <= m->tol_pos_m && FABS(wrap_angle(y[3] - goal[3])) <= m->tol_yaw_rad;
}

#ifdef VP_HOST_CLOCK
static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}
#endif

/* MissionController's loop over the steps of one chain of legs (simulate's while loop): stops
 * when the mission is finished, after max_steps steps, or where the next decision needs the
 * planner's geometry (a segment's goal reached with one to follow; a pending switch whose
 * target set is in view). states gets the state after each step, inputs each step's input,
 * step_s (may be NULL) each step's time. */
int vp_run(const vp_planner *const *legs, const vp_real *advance_depth, const vp_planner *target, vp_mission *m,
           vp_real y[4], int32_t max_steps, vp_real *states, vp_real *inputs, double *step_s, int32_t *steps_done) {
    if (m->n_legs < 1 || m->leg_index < 0 || m->leg_index >= m->n_legs || (m->pending && target == NULL))
        return VP_ERR_ARG;
    int32_t k = 0;
    int exit_code = VP_EXIT_STEPS;
    for (; k < max_steps; k++) {
#ifdef VP_HOST_CLOCK
        double tic = step_s != NULL ? now_s() : 0.0;
#else
        (void)step_s;
#endif
        if (!m->skip_first_advance) {
            if (!m->more_segments && !m->pending && goal_reached(m, y, m->segment_goal)) {
                exit_code = VP_EXIT_FINISHED;
                break;
            }
            int32_t next = m->leg_index + 1;
            if (next < m->n_legs && inside_cell(legs[next], y, advance_depth[m->leg_index])) {
                m->leg_index = next;
                vp_reset_guard(m);
            }
            if (m->pending) {
                if (vp_admissible(target, y, R(0.01))) {
                    exit_code = VP_EXIT_SWITCH_CHECK;
                    break;
                }
            } else if (m->more_segments && goal_reached(m, y, m->segment_goal)) {
                exit_code = VP_EXIT_SEGMENT_GOAL;
                break;
            }
        }
        m->skip_first_advance = 0;
        const vp_planner *pl = legs[m->leg_index];
        vp_real w[4], out[4];
        vp_velocity(pl, y, w);
        if (m->guarded) vp_guard(pl, m, y, w, out);
        else memcpy(out, w, sizeof out);
        y[0] = y[0] + out[0] * m->dt_s;
        y[1] = y[1] + out[1] * m->dt_s;
        y[2] = y[2] + out[2] * m->dt_s;
        y[3] = wrap_angle(y[3] + out[3] * m->dt_s);
        memcpy(inputs + 4 * k, out, sizeof out);
        memcpy(states + 4 * k, y, 4 * sizeof(vp_real));
#ifdef VP_HOST_CLOCK
        if (step_s != NULL) step_s[k] = now_s() - tic;
#endif
    }
    *steps_done = k;
    return exit_code;
}

/* ------------------------------------------------------------------ building a blob's buckets */

/* BoundaryFeatures._fill for every cell at once: cell c lists the segments whose distance from
 * its centre is within range plus half a cell diagonal and within a diagonal of the least one,
 * in ascending order. Returns how many entries the lists hold; bucket_items may be NULL (a
 * first call that counts). cell_min and cursor: scratch of one entry per cell. */
int64_t vp_fill_buckets(const vp_real *seg, int32_t n_seg, vp_real origin_x, vp_real origin_y, vp_real cell_m,
                        int32_t ni, int32_t nj, vp_real range_m, int32_t *bucket_start, int32_t *bucket_items,
                        vp_real *cell_min, int32_t *cursor) {
    int64_t n_cells = (int64_t)ni * nj;
    vp_real h = cell_m * SQRT(R(0.5));
    vp_real reach = range_m + h;
    for (int64_t c = 0; c < n_cells; c++) cell_min[c] = VP_INF;
    for (int pass = 0; pass < 3; pass++) {
        if (pass == 2) {
            if (bucket_items == NULL) break;
            for (int64_t c = 0; c < n_cells; c++) cursor[c] = bucket_start[c];
        }
        if (pass == 1) memset(bucket_start, 0, (size_t)(n_cells + 1) * sizeof(int32_t));
        for (int32_t s = 0; s < n_seg; s++) {
            const vp_real *row = seg + 10 * s;
            vp_real ax = row[0], ay = row[1], ex = row[2] - ax, ey = row[3] - ay;
            vp_real lo_x = min2(row[0], row[2]) - reach, hi_x = max2(row[0], row[2]) + reach;
            vp_real lo_y = min2(row[1], row[3]) - reach, hi_y = max2(row[1], row[3]) + reach;
            int32_t i0 = (int32_t)FLOOR(((lo_x - origin_x) / cell_m - R(0.5))) - 1;
            int32_t i1 = (int32_t)CEIL(((hi_x - origin_x) / cell_m - R(0.5))) + 1;
            int32_t j0 = (int32_t)FLOOR(((lo_y - origin_y) / cell_m - R(0.5))) - 1;
            int32_t j1 = (int32_t)CEIL(((hi_y - origin_y) / cell_m - R(0.5))) + 1;
            i0 = i0 < 0 ? 0 : i0;
            j0 = j0 < 0 ? 0 : j0;
            i1 = i1 > ni - 1 ? ni - 1 : i1;
            j1 = j1 > nj - 1 ? nj - 1 : j1;
            for (int32_t i = i0; i <= i1; i++) {
                vp_real cx = origin_x + ((vp_real)i + R(0.5)) * cell_m;
                for (int32_t j = j0; j <= j1; j++) {
                    vp_real cy = origin_y + ((vp_real)j + R(0.5)) * cell_m;
                    vp_real d = SQRT(segment_d2(cx, cy, ax, ay, ex, ey));
                    int64_t c = (int64_t)i * nj + j;
                    if (pass == 0) {
                        if (d <= reach && d < cell_min[c]) cell_min[c] = d;
                    } else if (d <= reach && d <= cell_min[c] + R(2.0) * h) {
                        if (pass == 1) bucket_start[c + 1]++;
                        else bucket_items[cursor[c]++] = s;
                    }
                }
            }
        }
        if (pass == 1)
            for (int64_t c = 0; c < n_cells; c++) bucket_start[c + 1] += bucket_start[c];
    }
    return bucket_start[n_cells];
}

/* ------------------------------------------------------------------ opening a blob */

/* A blob: int32 header {magic, version, sizeof(vp_real), n_ints, n_reals, planner record}, the
 * ints pool (the header is its start), padding to 8 bytes, the reals pool. Records hold
 * offsets into the pools; vp_open checks every one before the planner is used. */
typedef struct {
    const int32_t *ints;
    const vp_real *reals;
    int32_t n_ints, n_reals;
} pools_t;

static int ints_ok(const pools_t *b, int32_t off, int64_t count) {
    return off >= 0 && count >= 0 && (int64_t)off + count <= b->n_ints;
}

static int reals_ok(const pools_t *b, int32_t off, int64_t count) {
    return off >= 0 && count >= 0 && (int64_t)off + count <= b->n_reals;
}

/* features record: n_seg, seg off, ni, nj, bucket_start off, bucket_items off, n_items, params
 * off, index bytes (2 or 4: the bucket arrays' entries, packed in the ints pool) */
static int open_features(const pools_t *b, int32_t rec, vp_features *f) {
    if (!ints_ok(b, rec, 9)) return VP_ERR_BLOB;
    const int32_t *r = b->ints + rec;
    int64_t n_cells = (int64_t)r[2] * r[3];
    int32_t bytes = r[8];
    if (r[0] < 0 || r[2] < 1 || r[3] < 1 || r[6] < 0 || (bytes != 2 && bytes != 4) ||
        !reals_ok(b, r[1], 10 * (int64_t)r[0]) || !ints_ok(b, r[4], ((n_cells + 1) * bytes + 3) / 4) ||
        !ints_ok(b, r[5], ((int64_t)r[6] * bytes + 3) / 4) || !reals_ok(b, r[7], 4))
        return VP_ERR_BLOB;
    f->n_seg = r[0];
    f->seg = b->reals + r[1];
    f->ni = r[2];
    f->nj = r[3];
    f->index_bytes = bytes;
    f->bucket_start = b->ints + r[4];
    f->bucket_items = b->ints + r[5];
    if (bucket_index(f, f->bucket_start, 0) != 0 || bucket_index(f, f->bucket_start, n_cells) != r[6]) return VP_ERR_BLOB;
    for (int64_t c = 0; c < n_cells; c++)
        if (bucket_index(f, f->bucket_start, c + 1) < bucket_index(f, f->bucket_start, c)) return VP_ERR_BLOB;
    for (int32_t k = 0; k < r[6]; k++) {
        int32_t s = bucket_index(f, f->bucket_items, k);
        if (s < 0 || s >= f->n_seg) return VP_ERR_BLOB;
    }
    const vp_real *q = b->reals + r[7];
    f->origin_x = q[0];
    f->origin_y = q[1];
    f->cell_m = q[2];
    f->range_m = q[3];
    return f->cell_m > R(0.0) ? VP_OK : VP_ERR_BLOB;
}

/* radial record: n_rows, rows off, n_bseg, bseg off, star */
static int open_radial(const pools_t *b, int32_t rec, vp_radial *r) {
    if (!ints_ok(b, rec, 5)) return VP_ERR_BLOB;
    const int32_t *q = b->ints + rec;
    if (!reals_ok(b, q[1], 6 * (int64_t)q[0]) || !reals_ok(b, q[3], 4 * (int64_t)q[2])) return VP_ERR_BLOB;
    r->n_rows = q[0];
    r->rows = b->reals + q[1];
    r->n_bseg = q[2];
    r->bseg = b->reals + q[3];
    r->star = q[4];
    return VP_OK;
}

/* planner record: n_pois, pois off, radial records off (n_pois), shadow records off (n_pois,
 * -1 for none), n_pairs, pairs off, n_discs, discs off, on_poi, cell record (-1 for none),
 * n_rings, rings off, obstacle record, params off */
int vp_open(const void *blob, size_t n_bytes, vp_planner *out) {
    if (blob == NULL || out == NULL || n_bytes < 6 * sizeof(int32_t) || ((uintptr_t)blob % sizeof(vp_real)) != 0)
        return VP_ERR_ARG;
    const int32_t *head = (const int32_t *)blob;
    if (head[0] != VP_MAGIC || head[1] != VP_VERSION || head[2] != (int32_t)sizeof(vp_real) || head[3] < 6 ||
        head[4] < 0)
        return VP_ERR_BLOB;
    size_t ints_bytes = ((size_t)head[3] * sizeof(int32_t) + 7u) & ~(size_t)7u;
    if (n_bytes != ints_bytes + (size_t)head[4] * sizeof(vp_real)) return VP_ERR_BLOB;
    pools_t b = {head, (const vp_real *)((const char *)blob + ints_bytes), head[3], head[4]};
    int32_t rec = head[5];
    if (!ints_ok(&b, rec, 14)) return VP_ERR_BLOB;
    const int32_t *r = b.ints + rec;
    memset(out, 0, sizeof *out);
    out->n_pois = r[0];
    if (r[0] < 0 || r[0] > VP_MAX_POIS || !reals_ok(&b, r[1], 3 * (int64_t)r[0]) || !ints_ok(&b, r[2], r[0]) ||
        !ints_ok(&b, r[3], r[0]) || !reals_ok(&b, r[5], 3 * (int64_t)r[4]) || !reals_ok(&b, r[7], 2 * (int64_t)r[6]) ||
        !ints_ok(&b, r[11], 2 * (int64_t)r[10]) || !reals_ok(&b, r[13], VP_N_PARAMS))
        return VP_ERR_BLOB;
    out->pois = b.reals + r[1];
    for (int32_t l = 0; l < r[0]; l++) {
        if (open_radial(&b, b.ints[r[2] + l], &out->radial[l]) != VP_OK) return VP_ERR_BLOB;
        int32_t shadow = b.ints[r[3] + l];
        out->has_shadow[l] = shadow >= 0;
        if (shadow >= 0 && open_features(&b, shadow, &out->shadow[l]) != VP_OK) return VP_ERR_BLOB;
    }
    out->n_pairs = r[4];
    out->pairs = b.reals + r[5];
    out->n_discs = r[6];
    out->discs = b.reals + r[7];
    out->on_poi = r[8] != 0;
    out->has_cell = r[9] >= 0;
    if (out->has_cell && open_features(&b, r[9], &out->cell) != VP_OK) return VP_ERR_BLOB;
    out->n_rings = r[10];
    out->rings = b.ints + r[11];
    out->reals = b.reals;
    for (int32_t k = 0; k < r[10]; k++)
        if (out->rings[2 * k] < 0 || !reals_ok(&b, out->rings[2 * k + 1], 2 * (int64_t)out->rings[2 * k]))
            return VP_ERR_BLOB;
    if (open_features(&b, r[12], &out->obstacles) != VP_OK) return VP_ERR_BLOB;
    out->p = b.reals + r[13];
    return VP_OK;
}

/* ------------------------------------------------------------------ benchmark */

/* Seconds per vp_velocity call over the states, repeated: the step alone, no binding between. */
double vp_bench_steps(const vp_planner *pl, const vp_real *Y, int64_t n, int32_t repeats) {
#ifdef VP_HOST_CLOCK
    vp_real w[4];
    volatile vp_real sink = R(0.0); /* keeps the calls from being optimised away */
    double tic = now_s();
    for (int32_t k = 0; k < repeats; k++)
        for (int64_t i = 0; i < n; i++) {
            vp_velocity(pl, Y + 4 * i, w);
            sink = w[0];
        }
    (void)sink;
    return (now_s() - tic) / ((double)n * repeats);
#else
    (void)pl;
    (void)Y;
    (void)n;
    (void)repeats;
    return -1.0;
#endif
}
