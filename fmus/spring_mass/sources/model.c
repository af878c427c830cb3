/* model.c of the spring_mass FMU: a point mass on a linear spring and dashpot to an anchor,
 * m a + c v + k (x - anchor) = F + m g, in 3-D, integrated with the trapezoidal rule
 * (Newmark beta = 1/4, gamma = 1/2) in exactly the operation order of the Python `mass`
 * backend (structure_node/mass.py), so the two agree to rounding.
 * Value references: see fmus/generate.py (the modelDescription.xml is generated from it).
 */
#include <math.h>

#define MODEL_GUID "{8c4e810f-3df3-4a00-8276-176fa3c8a1c1}"

enum { VR_MASS = 0, VR_STIFFNESS = 1, VR_DAMPING = 2, VR_ANCHOR = 3, VR_DISPLACEMENT = 6,
       VR_INITIAL_VELOCITY = 9, VR_GRAVITY = 12, VR_FORCE = 15, VR_POSITION = 18,
       VR_VELOCITY = 21, VR_END = 24 };

struct State {
    double time;
    double m, k, c, anchor[3], u0[3], v0[3], g[3];   /* parameters */
    double f[3];                                      /* input: force on the node */
    double u[3], v[3], a[3];                          /* displacement from the anchor, ... */
};
struct Work { int unused; };

static void model_defaults(State *s) {
    memset(s, 0, sizeof *s);
    s->m = 1.0;
}

/* Start values are copied into the state here, and the start acceleration is made
 * consistent with the start load (as MassSpringBackend.set_initial_loads does). */
static int model_init(Instance *inst, State *s, Work *w) {
    (void)w;
    if (!(s->m > 0)) return set_msg(inst, "mass must be positive, got %g", s->m);
    if (s->k < 0 || s->c < 0) return set_msg(inst, "stiffness and damping must be >= 0");
    for (int j = 0; j < 3; j++) {
        s->u[j] = s->u0[j];
        s->v[j] = s->v0[j];
        s->a[j] = (s->f[j] + s->m * s->g[j] - s->k * s->u[j] - s->c * s->v[j]) / s->m;
    }
    return 0;
}

static int model_step(Instance *inst, State *s, Work *w, double t, double h) {
    (void)w;
    double m = s->m, c = s->c, k = s->k;
    double keff = k + 2 * c / h + 4 * m / (h * h);
    for (int j = 0; j < 3; j++) {
        double f = s->f[j] + m * s->g[j];
        double u = s->u[j], v = s->v[j], a = s->a[j];
        double rhs = f + m * (4 * u / (h * h) + 4 * v / h + a) + c * (2 * u / h + v);
        double u_new = rhs / keff;
        double v_new = 2 * (u_new - u) / h - v;
        a = 4 * (u_new - u) / (h * h) - 4 * v / h - a;
        if (!isfinite(u_new) || !isfinite(v_new))
            return set_msg(inst, "non-finite state at t = %g s (force[1,%d] = %g)", t + h, j + 1,
                           s->f[j]);
        s->u[j] = u_new; s->v[j] = v_new; s->a[j] = a;
    }
    return 0;
}

static int model_get_real(Instance *inst, const State *s, unsigned vr, double *v) {
    if (vr == VR_MASS) *v = s->m;
    else if (vr == VR_STIFFNESS) *v = s->k;
    else if (vr == VR_DAMPING) *v = s->c;
    else if (vr < VR_DISPLACEMENT) *v = s->anchor[vr - VR_ANCHOR];
    else if (vr < VR_INITIAL_VELOCITY) *v = s->u0[vr - VR_DISPLACEMENT];
    else if (vr < VR_GRAVITY) *v = s->v0[vr - VR_INITIAL_VELOCITY];
    else if (vr < VR_FORCE) *v = s->g[vr - VR_GRAVITY];
    else if (vr < VR_POSITION) *v = s->f[vr - VR_FORCE];
    else if (vr < VR_VELOCITY) {    /* in initialization mode the state is the start value */
        int j = vr - VR_POSITION;
        *v = s->anchor[j] + (inst->mode == MODE_STEP ? s->u[j] : s->u0[j]);
    } else if (vr < VR_END) {
        int j = vr - VR_VELOCITY;
        *v = inst->mode == MODE_STEP ? s->v[j] : s->v0[j];
    } else return set_msg(inst, "unknown value reference %u", vr);
    return 0;
}

static int model_set_real(Instance *inst, State *s, unsigned vr, double v) {
    if (vr >= VR_FORCE && vr < VR_POSITION) {
        if (!isfinite(v)) return set_msg(inst, "force[1,%d] is not finite (%g)", vr - VR_FORCE + 1, v);
        s->f[vr - VR_FORCE] = v;
        return 0;
    }
    if (vr >= VR_FORCE) return set_msg(inst, "value reference %u is not an input", vr);
    if (inst->mode == MODE_STEP)   /* parameters are fixed once initialized */
        return set_msg(inst, "parameter %u cannot change after initialization", vr);
    if (vr == VR_MASS) s->m = v;
    else if (vr == VR_STIFFNESS) s->k = v;
    else if (vr == VR_DAMPING) s->c = v;
    else if (vr < VR_DISPLACEMENT) s->anchor[vr - VR_ANCHOR] = v;
    else if (vr < VR_INITIAL_VELOCITY) s->u0[vr - VR_DISPLACEMENT] = v;
    else if (vr < VR_GRAVITY) s->v0[vr - VR_INITIAL_VELOCITY] = v;
    else s->g[vr - VR_GRAVITY] = v;
    return 0;
}

static int model_get_integer(Instance *inst, const State *s, unsigned vr, int *v) {
    (void)s; (void)v;
    return set_msg(inst, "no Integer variable with value reference %u", vr);
}

static int model_set_integer(Instance *inst, State *s, unsigned vr, int v) {
    (void)s; (void)v;
    return set_msg(inst, "no Integer variable with value reference %u", vr);
}
