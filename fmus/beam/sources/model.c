/* model.c of the beam FMU: a linear Euler-Bernoulli cantilever along x, bending in the x-z
 * plane, clamped at node 0. N two-node Hermite elements (deflection w and slope dw/dx per
 * node), consistent mass, Rayleigh damping C = alpha M + beta K, Newmark average
 * acceleration (beta = 1/4, gamma = 1/2: the trapezoidal rule, unconditionally stable).
 * The effective matrix K + 2/h C + 4/h^2 M is factorised (dense Cholesky, 2N unknowns) when
 * the step size changes, so fixed windows cost one forward/back substitution per step.
 * Loads: force[i,3] (N) and moment[i,2] (N m, about y); gravity[3] adds self-weight.
 * Rotation about y is phi = -dw/dx (a tip bending down towards -z turns positively about y).
 * Value references: see fmus/generate.py (BEAM_VR).
 */
#include <math.h>

#define MODEL_GUID "{3b0d4f2e-5a7c-4a61-9d55-0f1c2b7e6a90}"
#define NMAX 64                 /* elements; the Work matrices are (2 NMAX)^2 */
#define NDOF (2 * NMAX)

enum { VR_E = 0, VR_I, VR_RHOA, VR_L, VR_ALPHA, VR_BETA, VR_GZ, VR_N_INT = 0,
       VR_FORCE = 1000, VR_MOMENT = 2000, VR_POSITION = 3000, VR_ORIENTATION = 4000,
       VR_VELOCITY = 5000, VR_ANGULAR = 6000 };

struct State {
    double time;
    double E, I, rhoA, L, alpha, beta, gz;  /* parameters */
    int N;
    double f[NMAX + 1], m[NMAX + 1];        /* inputs per node: force z, moment y */
    double u[NDOF], v[NDOF], a[NDOF];       /* free dofs: (w, dw/dx) of nodes 1..N */
};

struct Work {
    double h;                               /* step the factor S belongs to; 0: none */
    double K[NDOF * NDOF], M[NDOF * NDOF], S[NDOF * NDOF];
    double rhs[NDOF], tmp[NDOF];
};

static void model_defaults(State *s) {
    memset(s, 0, sizeof *s);
    s->E = 1.2e9; s->I = 8.333333333333334e-09; s->rhoA = 1.0; s->L = 1.0; s->N = 20;
}

/* In-place Cholesky of the n x n row-major matrix A (lower triangle); 0 if positive definite. */
static int cholesky(double *A, int n) {
    for (int j = 0; j < n; j++) {
        double d = A[j * n + j];
        for (int k = 0; k < j; k++) d -= A[j * n + k] * A[j * n + k];
        if (!(d > 0)) return -1;
        A[j * n + j] = sqrt(d);
        for (int i = j + 1; i < n; i++) {
            double s = A[i * n + j];
            for (int k = 0; k < j; k++) s -= A[i * n + k] * A[j * n + k];
            A[i * n + j] = s / A[j * n + j];
        }
    }
    return 0;
}

static void cholesky_solve(const double *L, int n, double *x) {
    for (int i = 0; i < n; i++) {
        double s = x[i];
        for (int k = 0; k < i; k++) s -= L[i * n + k] * x[k];
        x[i] = s / L[i * n + i];
    }
    for (int i = n - 1; i >= 0; i--) {
        double s = x[i];
        for (int k = i + 1; k < n; k++) s -= L[k * n + i] * x[k];
        x[i] = s / L[i * n + i];
    }
}

static void matvec_add(const double *A, int n, const double *x, double *y) {
    for (int i = 0; i < n; i++) {
        double s = 0;
        for (int k = 0; k < n; k++) s += A[i * n + k] * x[k];
        y[i] += s;
    }
}

/* Nodal loads as a vector over the free dofs (node 0 is clamped: its load is a reaction). */
static void load_vector(const State *s, double *F) {
    int n = 2 * s->N;
    double le = s->L / s->N, q = s->rhoA * s->gz;
    for (int k = 0; k < n; k++) F[k] = 0;
    for (int i = 1; i <= s->N; i++) {
        F[2 * (i - 1)] += s->f[i];
        F[2 * (i - 1) + 1] -= s->m[i];        /* moment about y does work on phi = -dw/dx */
    }
    for (int e = 0; e < s->N; e++) {          /* consistent self-weight q per element */
        double fe[4] = {q * le / 2, q * le * le / 12, q * le / 2, -q * le * le / 12};
        for (int a = 0; a < 4; a++) {
            int dof = 2 * (e + a / 2) + a % 2 - 2;
            if (dof >= 0) F[dof] += fe[a];
        }
    }
}

static int model_init(Instance *inst, State *s, Work *w) {
    if (!(s->E > 0 && s->I > 0 && s->rhoA > 0 && s->L > 0))
        return set_msg(inst, "E, I, rhoA and L must be positive (E = %g, I = %g, rhoA = %g, "
                       "L = %g)", s->E, s->I, s->rhoA, s->L);
    if (s->N < 1 || s->N > NMAX) return set_msg(inst, "N = %d must be in 1..%d", s->N, NMAX);
    if (s->alpha < 0 || s->beta < 0) return set_msg(inst, "Rayleigh coefficients must be >= 0");
    int n = 2 * s->N;
    double le = s->L / s->N, k0 = s->E * s->I / (le * le * le), m0 = s->rhoA * le / 420;
    double ke[4][4] = {{12, 6 * le, -12, 6 * le}, {6 * le, 4 * le * le, -6 * le, 2 * le * le},
                       {-12, -6 * le, 12, -6 * le}, {6 * le, 2 * le * le, -6 * le, 4 * le * le}};
    double me[4][4] = {{156, 22 * le, 54, -13 * le}, {22 * le, 4 * le * le, 13 * le, -3 * le * le},
                       {54, 13 * le, 156, -22 * le}, {-13 * le, -3 * le * le, -22 * le, 4 * le * le}};
    memset(w->K, 0, sizeof w->K);
    memset(w->M, 0, sizeof w->M);
    for (int e = 0; e < s->N; e++)
        for (int a = 0; a < 4; a++)
            for (int b = 0; b < 4; b++) {
                int da = 2 * (e + a / 2) + a % 2 - 2, db = 2 * (e + b / 2) + b % 2 - 2;
                if (da < 0 || db < 0) continue;   /* clamped node 0 */
                w->K[da * n + db] += k0 * ke[a][b];
                w->M[da * n + db] += m0 * me[a][b];
            }
    /* Start at rest in the undeformed shape, with M a0 = F0 (the loads at the start time). */
    memset(s->u, 0, sizeof s->u);
    memset(s->v, 0, sizeof s->v);
    memcpy(w->S, w->M, sizeof(double) * n * n);
    if (cholesky(w->S, n) != 0) return set_msg(inst, "mass matrix is not positive definite");
    load_vector(s, s->a);
    cholesky_solve(w->S, n, s->a);
    w->h = 0;
    return 0;
}

static int model_step(Instance *inst, State *s, Work *w, double t, double h) {
    int n = 2 * s->N;
    if (h != w->h) {    /* S = K + 2/h C + 4/h^2 M, with C = alpha M + beta K */
        double cm = 4 / (h * h) + 2 * s->alpha / h, ck = 1 + 2 * s->beta / h;
        for (int k = 0; k < n * n; k++) w->S[k] = ck * w->K[k] + cm * w->M[k];
        if (cholesky(w->S, n) != 0)
            return set_msg(inst, "effective matrix not positive definite at h = %g", h);
        w->h = h;
    }
    /* rhs = F + M (4/h^2 u + 4/h v + a + alpha (2/h u + v)) + K beta (2/h u + v) */
    load_vector(s, w->rhs);
    for (int k = 0; k < n; k++)
        w->tmp[k] = 4 * s->u[k] / (h * h) + 4 * s->v[k] / h + s->a[k]
                    + s->alpha * (2 * s->u[k] / h + s->v[k]);
    matvec_add(w->M, n, w->tmp, w->rhs);
    for (int k = 0; k < n; k++) w->tmp[k] = s->beta * (2 * s->u[k] / h + s->v[k]);
    matvec_add(w->K, n, w->tmp, w->rhs);
    cholesky_solve(w->S, n, w->rhs);
    for (int k = 0; k < n; k++) {
        double u_new = w->rhs[k];
        double v_new = 2 * (u_new - s->u[k]) / h - s->v[k];
        double a_new = 4 * (u_new - s->u[k]) / (h * h) - 4 * s->v[k] / h - s->a[k];
        if (!isfinite(u_new) || !isfinite(v_new))
            return set_msg(inst, "non-finite state at t = %g s (dof %d)", t + h, k);
        s->u[k] = u_new; s->v[k] = v_new; s->a[k] = a_new;
    }
    return 0;
}

/* node i: 0 = clamped base; the outputs exist for nodes 0..N. */
static int node_of(Instance *inst, const State *s, unsigned vr, unsigned base, int per, int *i, int *j) {
    *i = (int)(vr - base) / per;
    *j = (int)(vr - base) % per;
    if (*i > s->N || *i > NMAX)
        return set_msg(inst, "value reference %u is node %d, but the beam has N = %d elements "
                       "(N + 1 nodes): regenerate modelDescription.xml for this N "
                       "(fmus/generate.py)", vr, *i + 1, s->N);
    return 0;
}

static int model_get_real(Instance *inst, const State *s, unsigned vr, double *v) {
    int i, j;
    int stepped = inst->mode == MODE_STEP;   /* before that the beam is at rest, undeformed */
    double w = 0, th = 0, wd = 0, thd = 0;
    switch (vr) {
        case VR_E: *v = s->E; return 0;
        case VR_I: *v = s->I; return 0;
        case VR_RHOA: *v = s->rhoA; return 0;
        case VR_L: *v = s->L; return 0;
        case VR_ALPHA: *v = s->alpha; return 0;
        case VR_BETA: *v = s->beta; return 0;
        case VR_GZ: *v = s->gz; return 0;
    }
    if (vr >= VR_FORCE && vr < VR_MOMENT) {
        if (node_of(inst, s, vr, VR_FORCE, 1, &i, &j)) return -1;
        *v = s->f[i]; return 0;
    }
    if (vr >= VR_MOMENT && vr < VR_POSITION) {
        if (node_of(inst, s, vr, VR_MOMENT, 1, &i, &j)) return -1;
        *v = s->m[i]; return 0;
    }
    unsigned base = vr >= VR_ANGULAR ? VR_ANGULAR : vr >= VR_VELOCITY ? VR_VELOCITY
                  : vr >= VR_ORIENTATION ? VR_ORIENTATION : VR_POSITION;
    if (vr < VR_POSITION || vr >= VR_ANGULAR + 3 * (NMAX + 1))
        return set_msg(inst, "unknown value reference %u", vr);
    if (node_of(inst, s, vr, base, base == VR_ORIENTATION ? 4 : 3, &i, &j)) return -1;
    if (i > 0 && stepped) {
        w = s->u[2 * (i - 1)]; th = s->u[2 * (i - 1) + 1];
        wd = s->v[2 * (i - 1)]; thd = s->v[2 * (i - 1) + 1];
    }
    if (base == VR_POSITION) *v = j == 0 ? i * s->L / s->N : j == 2 ? w : 0.0;
    else if (base == VR_VELOCITY) *v = j == 2 ? wd : 0.0;
    else if (base == VR_ANGULAR) *v = j == 1 ? -thd : 0.0;
    else *v = j == 0 ? cos(-th / 2) : j == 2 ? sin(-th / 2) : 0.0;   /* (w, x, y, z) about y */
    return 0;
}

static int model_set_real(Instance *inst, State *s, unsigned vr, double v) {
    int i, j;
    if (vr >= VR_FORCE && vr < VR_POSITION) {
        unsigned base = vr >= VR_MOMENT ? VR_MOMENT : VR_FORCE;
        if (node_of(inst, s, vr, base, 1, &i, &j)) return -1;
        if (!isfinite(v))
            return set_msg(inst, "%s[%d,%d] is not finite (%g)", base == VR_FORCE ? "force"
                           : "moment", i + 1, base == VR_FORCE ? 3 : 2, v);
        (base == VR_FORCE ? s->f : s->m)[i] = v;
        return 0;
    }
    if (vr > VR_GZ) return set_msg(inst, "value reference %u is not an input or parameter", vr);
    if (inst->mode == MODE_STEP)
        return set_msg(inst, "parameter %u cannot change after initialization", vr);
    double *p[] = {&s->E, &s->I, &s->rhoA, &s->L, &s->alpha, &s->beta, &s->gz};
    *p[vr] = v;
    return 0;
}

static int model_get_integer(Instance *inst, const State *s, unsigned vr, int *v) {
    if (vr != VR_N_INT) return set_msg(inst, "no Integer variable with value reference %u", vr);
    *v = s->N;
    return 0;
}

static int model_set_integer(Instance *inst, State *s, unsigned vr, int v) {
    if (vr != VR_N_INT) return set_msg(inst, "no Integer variable with value reference %u", vr);
    if (inst->mode == MODE_STEP) return set_msg(inst, "N cannot change after initialization");
    s->N = v;
    return 0;
}
