/* fmi2_frame.c: the FMI 2.0 co-simulation frame shared by the project's source FMUs.
 *
 * It owns the instance (allocation through the environment's callbacks, modes, logging),
 * the 34 fmi2* entry points FMPy resolves (unsupported ones are stubs that log and return
 * fmi2Error), and FMU state save/restore as a plain copy of the model's State struct.
 * The physics lives in model.c, included below, which defines:
 *   MODEL_GUID, State (plain data: parameters, inputs, states), Work (derived data that
 *   depends only on parameters and the step size, rebuilt on demand), and
 *   model_defaults, model_init, model_step, model_get_real, model_set_real,
 *   model_get_integer, model_set_integer (return 0, or -1 with a message in inst->msg).
 * Each FMU's sources/ holds a copy of this file next to its model.c (one translation unit,
 * listed in modelDescription.xml), so every FMU stays a self-contained archive.
 */
#include <stdarg.h>
#include <stdio.h>
#include <string.h>
#include "fmi2Functions.h"

typedef enum { MODE_INSTANTIATED, MODE_INIT, MODE_STEP, MODE_TERMINATED } Mode;

typedef struct State State;
typedef struct Work Work;

typedef struct {
    fmi2CallbackFunctions cb;
    char name[128];
    Mode mode;
    char msg[512];          /* the model's last error message, sent to the logger */
    State *s;
    Work *w;
} Instance;

static fmi2Status fail(Instance *inst, fmi2Status status, const char *fn) {
    if (inst && inst->cb.logger)
        inst->cb.logger(inst->cb.componentEnvironment, inst->name, status, "logStatusError",
                        "%s: %s", fn, inst->msg[0] ? inst->msg : "failed");
    return status;
}

static int set_msg(Instance *inst, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(inst->msg, sizeof inst->msg, fmt, ap);
    va_end(ap);
    return -1;
}

#include "model.c"

/* ---- version, logging --------------------------------------------------------------- */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) {
    (void)c; (void)on; (void)n; (void)cat;
    return fmi2OK;
}

/* ---- life cycle ------------------------------------------------------------------------ */
fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid,
                              fmi2String resources, const fmi2CallbackFunctions *cb,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    (void)resources; (void)visible; (void)loggingOn;
    if (!cb || !cb->allocateMemory || !cb->freeMemory) return NULL;
    if (type != fmi2CoSimulation || !guid || strcmp(guid, MODEL_GUID) != 0) {
        if (cb->logger)
            cb->logger(cb->componentEnvironment, name, fmi2Error, "logStatusError",
                       "fmi2Instantiate: %s", type != fmi2CoSimulation
                       ? "only co-simulation is supported" : "GUID does not match the model");
        return NULL;
    }
    Instance *inst = cb->allocateMemory(1, sizeof(Instance));
    if (!inst) return NULL;
    inst->s = cb->allocateMemory(1, sizeof(State));
    inst->w = cb->allocateMemory(1, sizeof(Work));
    if (!inst->s || !inst->w) {
        cb->freeMemory(inst->s); cb->freeMemory(inst->w); cb->freeMemory(inst);
        return NULL;
    }
    inst->cb = *cb;
    snprintf(inst->name, sizeof inst->name, "%s", name ? name : "instance");
    inst->mode = MODE_INSTANTIATED;
    model_defaults(inst->s);
    return inst;
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *inst = c;
    if (!inst) return;
    fmi2CallbackFreeMemory freeMemory = inst->cb.freeMemory;
    freeMemory(inst->s);
    freeMemory(inst->w);
    freeMemory(inst);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol,
                               fmi2Real start, fmi2Boolean stopDef, fmi2Real stop) {
    (void)tolDef; (void)tol; (void)stopDef; (void)stop;
    ((Instance *)c)->s->time = start;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    ((Instance *)c)->mode = MODE_INIT;
    return fmi2OK;
}

/* The model computes its derived data and consistent start accelerations here, from the
 * parameters and the inputs set during initialization (the loads at the start time). */
fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *inst = c;
    inst->msg[0] = 0;
    if (model_init(inst, inst->s, inst->w) != 0) return fail(inst, fmi2Error, "fmi2ExitInitializationMode");
    inst->mode = MODE_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) { ((Instance *)c)->mode = MODE_TERMINATED; return fmi2OK; }

fmi2Status fmi2Reset(fmi2Component c) {
    Instance *inst = c;
    model_defaults(inst->s);
    inst->mode = MODE_INSTANTIATED;
    return fmi2OK;
}

/* ---- values ------------------------------------------------------------------------------ */
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    Instance *inst = c;
    for (size_t i = 0; i < n; i++)
        if (model_get_real(inst, inst->s, vr[i], &v[i]) != 0) return fail(inst, fmi2Error, "fmi2GetReal");
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    Instance *inst = c;
    for (size_t i = 0; i < n; i++)
        if (model_set_real(inst, inst->s, vr[i], v[i]) != 0) return fail(inst, fmi2Error, "fmi2SetReal");
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    Instance *inst = c;
    for (size_t i = 0; i < n; i++)
        if (model_get_integer(inst, inst->s, vr[i], &v[i]) != 0) return fail(inst, fmi2Error, "fmi2GetInteger");
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
    Instance *inst = c;
    for (size_t i = 0; i < n; i++)
        if (model_set_integer(inst, inst->s, vr[i], v[i]) != 0) return fail(inst, fmi2Error, "fmi2SetInteger");
    return fmi2OK;
}

/* ---- stepping ------------------------------------------------------------------------------ */
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior) {
    Instance *inst = c;
    (void)noSetPrior;
    inst->msg[0] = 0;
    if (inst->mode != MODE_STEP) {
        set_msg(inst, "called outside step mode");
        return fail(inst, fmi2Error, "fmi2DoStep");
    }
    if (!(h > 0)) {
        set_msg(inst, "communication step size %g is not positive", h);
        return fail(inst, fmi2Error, "fmi2DoStep");
    }
    if (model_step(inst, inst->s, inst->w, t, h) != 0) return fail(inst, fmi2Error, "fmi2DoStep");
    inst->s->time = t + h;
    return fmi2OK;
}

/* ---- FMU state: the State struct is plain data, so a copy is a complete snapshot ---------- */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *st) {
    Instance *inst = c;
    if (!*st) *st = inst->cb.allocateMemory(1, sizeof(State));
    if (!*st) { set_msg(inst, "out of memory"); return fail(inst, fmi2Error, "fmi2GetFMUstate"); }
    memcpy(*st, inst->s, sizeof(State));
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate st) {
    Instance *inst = c;
    if (!st) { set_msg(inst, "null state"); return fail(inst, fmi2Error, "fmi2SetFMUstate"); }
    memcpy(inst->s, st, sizeof(State));
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *st) {
    Instance *inst = c;
    if (st && *st) { inst->cb.freeMemory(*st); *st = NULL; }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate st, size_t *size) {
    (void)c; (void)st;
    *size = sizeof(State);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate st, fmi2Byte out[], size_t size) {
    Instance *inst = c;
    if (size < sizeof(State)) { set_msg(inst, "buffer too small"); return fail(inst, fmi2Error, "fmi2SerializeFMUstate"); }
    memcpy(out, st, sizeof(State));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte in[], size_t size, fmi2FMUstate *st) {
    Instance *inst = c;
    if (size != sizeof(State)) { set_msg(inst, "wrong size"); return fail(inst, fmi2Error, "fmi2DeSerializeFMUstate"); }
    if (!*st) *st = inst->cb.allocateMemory(1, sizeof(State));
    if (!*st) { set_msg(inst, "out of memory"); return fail(inst, fmi2Error, "fmi2DeSerializeFMUstate"); }
    memcpy(*st, in, sizeof(State));
    return fmi2OK;
}

/* ---- not supported: FMPy resolves every symbol, so each exists and says why it fails ------ */
#define UNSUPPORTED(call)                                             \
    do {                                                              \
        set_msg((Instance *)c, "not supported by this FMU");          \
        return fail((Instance *)c, fmi2Error, call);                  \
    } while (0)

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
    (void)vr; (void)v; if (n == 0) return fmi2OK; UNSUPPORTED("fmi2GetBoolean"); }
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) {
    (void)vr; (void)v; if (n == 0) return fmi2OK; UNSUPPORTED("fmi2SetBoolean"); }
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) {
    (void)vr; (void)v; if (n == 0) return fmi2OK; UNSUPPORTED("fmi2GetString"); }
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) {
    (void)vr; (void)v; if (n == 0) return fmi2OK; UNSUPPORTED("fmi2SetString"); }
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference z[], size_t nz,
                                        const fmi2Real du[], fmi2Real dz[]) {
    (void)u; (void)nu; (void)z; (void)nz; (void)du; (void)dz; UNSUPPORTED("fmi2GetDirectionalDerivative"); }
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                       const fmi2Integer order[], const fmi2Real v[]) {
    (void)vr; (void)n; (void)order; (void)v; UNSUPPORTED("fmi2SetRealInputDerivatives"); }
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                        const fmi2Integer order[], fmi2Real v[]) {
    (void)vr; (void)n; (void)order; (void)v; UNSUPPORTED("fmi2GetRealOutputDerivatives"); }
fmi2Status fmi2CancelStep(fmi2Component c) { UNSUPPORTED("fmi2CancelStep"); }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) {
    (void)k; (void)v; UNSUPPORTED("fmi2GetStatus"); }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) {
    Instance *inst = c;
    if (k == fmi2LastSuccessfulTime) { *v = inst->s->time; return fmi2OK; }
    UNSUPPORTED("fmi2GetRealStatus"); }
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) {
    (void)k; (void)v; UNSUPPORTED("fmi2GetIntegerStatus"); }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) {
    (void)k; (void)v; UNSUPPORTED("fmi2GetBooleanStatus"); }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) {
    (void)k; (void)v; UNSUPPORTED("fmi2GetStringStatus"); }
