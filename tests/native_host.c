/* A minimal native FMI 2.0 co-simulation host, as C/C++ tools (fmusim, OMSimulator's
 * binary, the Compliance Checker) load an FMU: dlopen() the unzipped FMU's
 * binaries/linux64/<model>.so with RTLD_LOCAL into a process without Python.
 * tests/test_native_host.py compiles it with the system compiler and runs it with
 * a cleared environment.
 *
 *   native_host FMU_DIR MODEL GUID STOP STEP LOADS INSTANCES [r:VR=VALUE | i:VR=VALUE | s:VR=VALUE | o:VR] ...
 *
 * LOADS times (as a tool that loads the FMU per run does): open the library, and
 * for each of INSTANCES instances in turn instantiate, set the start values,
 * initialize, print "instance N stepping", step from 0 to STOP by STEP, print "instance N vr VR = VALUE" for
 * every o:VR, terminate and free; then close the library. Any FMI call that does
 * not return fmi2OK ends the program with exit code 1.
 */

#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define MAX_VARIABLES 64
#define FIRST_VARIABLE_ARGUMENT 8

static void logger(fmi2ComponentEnvironment environment, fmi2String instance, fmi2Status status,
                   fmi2String category, fmi2String message, ...)
{
    va_list arguments;
    (void)environment;
    fprintf(stderr, "[%s] %s (status %d): ", instance != NULL ? instance : "?", category, (int)status);
    va_start(arguments, message);
    vfprintf(stderr, message, arguments);
    va_end(arguments);
    fputc('\n', stderr);
}

static void *load(void *library, const char *name)
{
    void *function = dlsym(library, name);
    if (function == NULL) {
        fprintf(stderr, "native_host: the FMU has no %s\n", name);
        exit(1);
    }
    return function;
}

static void check(fmi2Status status, const char *call)
{
    if (status != fmi2OK) {
        fprintf(stderr, "native_host: %s returned status %d\n", call, (int)status);
        exit(1);
    }
}

static fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

/* One load of the library: INSTANCES instances run one after the other, numbered from first_instance. */
static void run_loaded(const char *binary, const char *resources, const char *model, const char *guid, double stop,
                       double step, int instances, int first_instance, int argc, char **argv)
{
    fmi2ValueReference outputs[MAX_VARIABLES];
    void *library = dlopen(binary, RTLD_NOW | RTLD_LOCAL);
    if (library == NULL) {
        fprintf(stderr, "native_host: dlopen failed: %s\n", dlerror());
        exit(1);
    }
    fmi2InstantiateTYPE *instantiate = load(library, "fmi2Instantiate");
    fmi2SetupExperimentTYPE *setup_experiment = load(library, "fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter_initialization = load(library, "fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exit_initialization = load(library, "fmi2ExitInitializationMode");
    fmi2SetRealTYPE *set_real = load(library, "fmi2SetReal");
    fmi2SetIntegerTYPE *set_integer = load(library, "fmi2SetInteger");
    fmi2SetStringTYPE *set_string = load(library, "fmi2SetString");
    fmi2GetRealTYPE *get_real = load(library, "fmi2GetReal");
    fmi2DoStepTYPE *do_step = load(library, "fmi2DoStep");
    fmi2TerminateTYPE *terminate = load(library, "fmi2Terminate");
    fmi2FreeInstanceTYPE *free_instance = load(library, "fmi2FreeInstance");

    for (int n = first_instance; n < first_instance + instances; n++) {
        char name[64];
        size_t output_count = 0;
        snprintf(name, sizeof name, "%s_%d", model, n);
        fmi2Component instance = instantiate(name, fmi2CoSimulation, guid, resources, &callbacks, fmi2False, fmi2False);
        if (instance == NULL) {
            fprintf(stderr, "native_host: fmi2Instantiate returned NULL\n");
            exit(1);
        }
        for (int a = FIRST_VARIABLE_ARGUMENT; a < argc; a++) {
            char kind = argv[a][0];
            fmi2ValueReference vr = (fmi2ValueReference)strtoul(argv[a] + 2, NULL, 10);
            const char *value = strchr(argv[a], '=');
            if (kind == 'o') {
                if (output_count == MAX_VARIABLES) exit(2);
                outputs[output_count++] = vr;
                continue;
            }
            if (value == NULL) {
                fprintf(stderr, "native_host: %s has no value\n", argv[a]);
                exit(2);
            }
            value++;
            if (kind == 'r') {
                fmi2Real real = atof(value);
                check(set_real(instance, &vr, 1, &real), "fmi2SetReal");
            } else if (kind == 'i') {
                fmi2Integer integer = atoi(value);
                check(set_integer(instance, &vr, 1, &integer), "fmi2SetInteger");
            } else if (kind == 's') {
                fmi2String string = value;
                check(set_string(instance, &vr, 1, &string), "fmi2SetString");
            } else {
                fprintf(stderr, "native_host: unknown argument %s\n", argv[a]);
                exit(2);
            }
        }
        check(setup_experiment(instance, fmi2False, 0.0, 0.0, fmi2True, stop), "fmi2SetupExperiment");
        check(enter_initialization(instance), "fmi2EnterInitializationMode");
        check(exit_initialization(instance), "fmi2ExitInitializationMode");
        printf("instance %d stepping\n", n); /* a host's progress, for a test waiting to interrupt it */
        fflush(stdout);
        /* steps counted, not accumulated, so the last one ends at STOP */
        long steps = (long)(stop / step + 0.5);
        for (long k = 0; k < steps; k++) check(do_step(instance, k * step, step, fmi2True), "fmi2DoStep");
        for (size_t i = 0; i < output_count; i++) {
            fmi2Real value;
            check(get_real(instance, &outputs[i], 1, &value), "fmi2GetReal");
            printf("instance %d vr %u = %.17g\n", n, (unsigned)outputs[i], value);
        }
        check(terminate(instance), "fmi2Terminate");
        free_instance(instance);
    }
    if (dlclose(library) != 0) {
        fprintf(stderr, "native_host: dlclose failed: %s\n", dlerror());
        exit(1);
    }
}

int main(int argc, char **argv)
{
    char binary[4096], resources[4096];
    if (argc < FIRST_VARIABLE_ARGUMENT) {
        fprintf(stderr, "usage: %s FMU_DIR MODEL GUID STOP STEP LOADS INSTANCES [r:VR=V|i:VR=V|s:VR=V|o:VR]...\n",
                argv[0]);
        return 2;
    }
    const char *fmu_dir = argv[1], *model = argv[2], *guid = argv[3];
    double stop = atof(argv[4]), step = atof(argv[5]);
    int loads = atoi(argv[6]), instances = atoi(argv[7]);
    snprintf(binary, sizeof binary, "%s/binaries/linux64/%s.so", fmu_dir, model);
    snprintf(resources, sizeof resources, "file://%s/resources", fmu_dir);
    for (int l = 0; l < loads; l++)
        run_loaded(binary, resources, model, guid, stop, step, instances, l * instances, argc, argv);
    fflush(stdout);
    return 0;
}
