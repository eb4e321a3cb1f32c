/* The FMUs' linux64 binary for native hosts: prepares Python, then forwards every
 * FMI 2.0 co-simulation call to pythonfmu's export library.
 *
 * pythonfmu's library (shipped beside this one as <model>-pythonfmu.so) expects
 * to be loaded into a process that already runs Python: it has no libpython
 * dependency, so a C/C++ host that dlopen()s it directly fails with "undefined
 * symbol: _Py_NoneStruct". build_fmu.py puts this loader in its place. When the
 * library is loaded (a constructor) it
 *
 *   1. looks for a Python already running in the process (Py_IsInitialized
 *      visible to dlsym, and true): a Python host (fmpy, libcosimpy, ecos, a Dask worker) is used as
 *      it is, nothing else is loaded;
 *   2. otherwise reads resources/stiffspring-python.cfg, the Python the FMU was
 *      built with (its libpython, home and site-packages), sets PYTHONHOME and
 *      PYTHONPATH where the host has not set them (a host's PYTHONHOME,
 *      PYTHONPATH or VIRTUAL_ENV wins), loads libpython with RTLD_GLOBAL
 *      (extension modules such as math and numpy find the interpreter's symbols
 *      only in the global scope, and a host opens FMUs with RTLD_LOCAL) and
 *      starts the interpreter (initialize_python says why here);
 *   3. loads pythonfmu's library (RTLD_LOCAL), resolves its FMI functions and
 *      guards its exit-time double free (release_pythonfmu_state).
 *
 * A failure is kept as a message: fmi2Instantiate reports it through the host's
 * logger and returns NULL, every other call returns fmi2Error. Nothing here
 * aborts the host. libpython is never unloaded (extension modules cannot be).
 */

#define _GNU_SOURCE
#include <dlfcn.h>
#include <libgen.h>
#include <limits.h>
#include <pthread.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#include "fmi2Functions.h"

#define CONFIG_NAME "stiffspring-python.cfg"
#define REAL_LIBRARY_SUFFIX "-pythonfmu.so"
#define MESSAGE_SIZE 2048
#define VALUE_SIZE 4096

/* Every FMI 2.0 function pythonfmu's export library defines (co-simulation and the common ones). */
#define FMI2_FUNCTIONS(X) \
    X(fmi2GetTypesPlatform) X(fmi2GetVersion) X(fmi2SetDebugLogging) X(fmi2Instantiate) X(fmi2FreeInstance) \
    X(fmi2SetupExperiment) X(fmi2EnterInitializationMode) X(fmi2ExitInitializationMode) X(fmi2Terminate) \
    X(fmi2Reset) X(fmi2GetReal) X(fmi2GetInteger) X(fmi2GetBoolean) X(fmi2GetString) X(fmi2SetReal) \
    X(fmi2SetInteger) X(fmi2SetBoolean) X(fmi2SetString) X(fmi2GetFMUstate) X(fmi2SetFMUstate) \
    X(fmi2FreeFMUstate) X(fmi2SerializedFMUstateSize) X(fmi2SerializeFMUstate) X(fmi2DeSerializeFMUstate) \
    X(fmi2GetDirectionalDerivative) X(fmi2SetRealInputDerivatives) X(fmi2GetRealOutputDerivatives) \
    X(fmi2DoStep) X(fmi2CancelStep) X(fmi2GetStatus) X(fmi2GetRealStatus) X(fmi2GetIntegerStatus) \
    X(fmi2GetBooleanStatus) X(fmi2GetStringStatus)

#define DECLARE_POINTER(name) name##TYPE *name;
static struct { FMI2_FUNCTIONS(DECLARE_POINTER) } real;

static void *real_library = NULL;
static char failure[MESSAGE_SIZE] = "";
/* Whether this loader started Python (a native host), and the host's SIGINT action before it did. */
static int started_python = 0;
static struct sigaction host_interrupt;

static void fail(const char *format, ...)
{
    va_list arguments;
    va_start(arguments, format);
    vsnprintf(failure, sizeof failure, format, arguments);
    va_end(arguments);
}

/* Formats a path into out; 0 (and a failure message) if it does not fit. */
static int format_path(char *out, size_t size, const char *format, ...)
{
    va_list arguments;
    int length;
    va_start(arguments, format);
    length = vsnprintf(out, size, format, arguments);
    va_end(arguments);
    if (length < 0 || (size_t)length >= size) {
        fail("a path is longer than %zu characters: %s...", size - 1, out);
        return 0;
    }
    return 1;
}

/* The value of "key=value" in the config file, or NULL. */
static const char *config_value(const char *config, const char *key, char *value)
{
    FILE *file = fopen(config, "r");
    char line[VALUE_SIZE + 64];
    size_t key_length = strlen(key);
    const char *found = NULL;
    if (file == NULL) return NULL;
    while (fgets(line, sizeof line, file) != NULL) {
        if (strncmp(line, key, key_length) == 0 && line[key_length] == '=') {
            char *start = line + key_length + 1;
            start[strcspn(start, "\r\n")] = '\0';
            snprintf(value, VALUE_SIZE, "%s", start);
            found = value;
            break;
        }
    }
    fclose(file);
    return found;
}

static int file_exists(const char *path)
{
    FILE *file = fopen(path, "r");
    if (file == NULL) return 0;
    fclose(file);
    return 1;
}

static int is_directory(const char *path)
{
    struct stat found;
    return stat(path, &found) == 0 && S_ISDIR(found.st_mode);
}

/* Whether every folder of the recorded site-packages (a PYTHONPATH, colon-separated) is still there.
 * Without this check a moved or deleted environment went unnoticed: Python then started on its
 * own site-packages, where the FMU ran on other package versions or failed at its first step. */
static int has_recorded_packages(const char *path, const char *config)
{
    char folders[VALUE_SIZE];
    snprintf(folders, sizeof folders, "%s", path);
    for (char *folder = strtok(folders, ":"); folder != NULL; folder = strtok(NULL, ":")) {
        if (!is_directory(folder)) {
            fail("the Python packages this FMU was built with are gone: no folder %s (recorded in %s as its "
                 "site-packages); the environment was moved or deleted. Rebuild the FMU with build_fmu.py from "
                 "the environment as it is now, or set PYTHONPATH (or VIRTUAL_ENV) to where its packages are",
                 folder, config);
            return 0;
        }
    }
    return 1;
}

/* Whether home (a PYTHONHOME: prefix[:exec_prefix]) holds Python version's standard library.
 * Checked here because Py_Initialize aborts the whole process when it finds none. */
static int has_standard_library(const char *home, const char *version, const char *config)
{
    char prefix[VALUE_SIZE], os_module[PATH_MAX];
    snprintf(prefix, sizeof prefix, "%s", home);
    prefix[strcspn(prefix, ":")] = '\0';
    if (!format_path(os_module, sizeof os_module, "%s/lib/python%s/os.py", prefix, version)) return 0;
    if (!file_exists(os_module)) {
        fail("no Python %s standard library under PYTHONHOME %s (from %s): no %s; set PYTHONHOME to the "
             "Python the FMU was built with, or rebuild the FMU with build_fmu.py",
             version, home, getenv("PYTHONHOME") != NULL ? "the environment" : config, os_module);
        return 0;
    }
    return 1;
}

/* Starts the interpreter on the thread loading the FMU, rather than leaving it to pythonfmu.
 *
 * pythonfmu starts Python on a worker thread of its own that then only waits. Python
 * installs its SIGINT handler (when any module imports `signal`), and that handler
 * only sets a flag for the thread Python was started on: measured here, Ctrl-C (SIGINT)
 * no longer stopped a native host running MassSpring; the run went on until killed.
 * Started here, pythonfmu sees a running Python and leaves it alone; the host's SIGINT
 * disposition is restored after each fmi2Instantiate (restore_host_interrupt). The
 * interpreter is never finalized (it lives until the process exits; a finalized
 * interpreter cannot import numpy again). The thread state is released, as pythonfmu
 * does, so that each FMI call takes the GIL wherever the host calls it from. */
static int initialize_python(void *python, const char *libpython)
{
    int (*is_initialized)(void) = (int (*)(void))dlsym(python, "Py_IsInitialized");
    void (*initialize)(int) = (void (*)(int))dlsym(python, "Py_InitializeEx");
    void *(*save_thread)(void) = (void *(*)(void))dlsym(python, "PyEval_SaveThread");
    if (is_initialized == NULL || initialize == NULL || save_thread == NULL) {
        fail("%s lacks Py_IsInitialized, Py_InitializeEx or PyEval_SaveThread: not a Python library", libpython);
        return 0;
    }
    if (!is_initialized()) {
        sigaction(SIGINT, NULL, &host_interrupt);
        started_python = 1;
        initialize(0); /* 0: Python installs no signal handlers of its own at start */
        save_thread();
    }
    return 1;
}

/* The host's SIGINT handling back, after Python (importing `signal`) may have taken it over. */
static void restore_host_interrupt(void)
{
    if (started_python) sigaction(SIGINT, &host_interrupt, NULL);
}

/* Step 2 of the header: the environment and libpython, for a process without Python. */
static int start_python(const char *binaries, int libpython_loaded)
{
    char config[PATH_MAX], libpython[VALUE_SIZE], home[VALUE_SIZE], path[VALUE_SIZE], version[VALUE_SIZE];
    char soname[VALUE_SIZE], candidate[PATH_MAX];
    void *python;
    const char *host_home = getenv("PYTHONHOME"), *virtual_env = getenv("VIRTUAL_ENV");

    if (!format_path(config, sizeof config, "%s/../../resources/" CONFIG_NAME, binaries)) return 0;
    if (config_value(config, "libpython", libpython) == NULL || config_value(config, "home", home) == NULL ||
        config_value(config, "path", path) == NULL || config_value(config, "version", version) == NULL) {
        fail("no Python in this process and no complete %s (keys libpython, home, path, version): "
             "rebuild the FMU with build_fmu.py", config);
        return 0;
    }
    if (!has_standard_library(host_home != NULL && host_home[0] != '\0' ? host_home : home, version, config))
        return 0;
    if (host_home != NULL && host_home[0] != '\0') {
        /* the host's Python: its libpython, when it has one with the recorded name */
        snprintf(soname, sizeof soname, "%s", libpython);
        if (format_path(candidate, sizeof candidate, "%s/lib/%s", host_home, basename(soname)) &&
            file_exists(candidate))
            snprintf(libpython, sizeof libpython, "%s", candidate);
    } else {
        setenv("PYTHONHOME", home, 0);
    }
    if (getenv("PYTHONPATH") == NULL) {
        if (virtual_env != NULL && virtual_env[0] != '\0') {
            if (!format_path(candidate, sizeof candidate, "%s/lib/python%s/site-packages", virtual_env, version))
                return 0;
            setenv("PYTHONPATH", candidate, 0);
        } else {
            if (!has_recorded_packages(path, config)) return 0;
            setenv("PYTHONPATH", path, 0);
        }
    }
    /* a libpython already in the global scope (a host that embeds Python but has not started it) is used */
    python = libpython_loaded ? RTLD_DEFAULT : dlopen(libpython, RTLD_NOW | RTLD_GLOBAL);
    if (python == NULL) {
        fail("cannot load the Python library %s (recorded in %s): %s", libpython, config, dlerror());
        return 0;
    }
    return initialize_python(python, libpython);
}

/* pythonfmu's library cannot be unloaded (its C++ symbols are STB_GNU_UNIQUE, which
 * makes it RTLD_NODELETE), so at process exit its static shared_ptr holding the
 * interpreter state is destroyed by the exit handlers first and then assigned
 * nullptr again by its finalizePythonInterpreter destructor function: a double
 * free, measured here as "free(): corrupted unsorted chunks" in every native run
 * whose host exits normally. Calling finalizePythonInterpreter earlier, from a
 * handler registered after the library was loaded (so run before that static
 * destructor, or when this loader is unloaded), leaves an empty pointer for both. */
static void (*release_python_state)(void) = NULL;

static void release_pythonfmu_state(void)
{
    if (release_python_state != NULL) release_python_state();
}

__attribute__((constructor)) static void load_pythonfmu(void)
{
    Dl_info self;
    char own_path[PATH_MAX], binaries[PATH_MAX], stem[PATH_MAX], real_path[PATH_MAX];
    char *dot;
    int (*running)(void);

    if (dladdr((void *)&load_pythonfmu, &self) == 0 || self.dli_fname == NULL) {
        fail("cannot find this FMU binary's own path (dladdr failed)");
        return;
    }
    /* dirname() and basename() may modify their argument: each gets its own copy */
    snprintf(own_path, sizeof own_path, "%s", self.dli_fname);
    snprintf(binaries, sizeof binaries, "%s", dirname(own_path));
    snprintf(own_path, sizeof own_path, "%s", self.dli_fname);
    snprintf(stem, sizeof stem, "%s", basename(own_path));
    dot = strrchr(stem, '.');
    if (dot != NULL) *dot = '\0';

    running = (int (*)(void))dlsym(RTLD_DEFAULT, "Py_IsInitialized");
    if ((running == NULL || !running()) && !start_python(binaries, running != NULL)) return;

    if (!format_path(real_path, sizeof real_path, "%s/%s" REAL_LIBRARY_SUFFIX, binaries, stem)) return;
    real_library = dlopen(real_path, RTLD_NOW | RTLD_LOCAL);
    if (real_library == NULL) {
        fail("cannot load pythonfmu's library %s: %s", real_path, dlerror());
        return;
    }
#define RESOLVE(name)                                                                   \
    real.name = (name##TYPE *)dlsym(real_library, #name);                               \
    if (real.name == NULL) {                                                            \
        fail("pythonfmu's library %s has no %s", real_path, #name);                     \
        dlclose(real_library);                                                          \
        real_library = NULL;                                                            \
        return;                                                                         \
    }
    FMI2_FUNCTIONS(RESOLVE)
#undef RESOLVE
    release_python_state = (void (*)(void))dlsym(real_library, "finalizePythonInterpreter");
    if (release_python_state != NULL) atexit(release_pythonfmu_state);
}

__attribute__((destructor)) static void unload_pythonfmu(void)
{
    /* balances this loader's dlopen; the library itself stays (RTLD_NODELETE, see above) */
    if (real_library != NULL) dlclose(real_library);
    real_library = NULL;
}

#define READY (real_library != NULL)

#define MAX_CATEGORIES 16
#define CATEGORY_SIZE 64

/* Each live instance's name and logger, for the refusals made here rather than in Python, and the
 * logger pythonfmu is given instead of the host's (relay_log). */
typedef struct Instance {
    fmi2Component component;
    fmi2CallbackFunctions callbacks; /* a copy: the host's struct need not outlive fmi2Instantiate */
    fmi2CallbackFunctions relayed;   /* pythonfmu's: the host's with relay_log (pythonfmu keeps a pointer to it) */
    char name[256];
    int fatal; /* a call returned fmi2Fatal: see fatal_guard */
    int host_logging; /* loggingOn as the host last set it (pythonfmu always logs to relay_log) */
    size_t categories; /* the host's categories (0: all) */
    char category[MAX_CATEGORIES][CATEGORY_SIZE];
    int error_logged; /* the current call logged a message with status fmi2Error or fmi2Fatal */
    int initializing; /* between an accepted fmi2EnterInitializationMode and the fmi2ExitInitializationMode */
    struct Instance *next;
} Instance;

static Instance *instances = NULL;
static pthread_mutex_t instances_lock = PTHREAD_MUTEX_INITIALIZER;

static void remember_instance(Instance *instance, fmi2Component component)
{
    instance->component = component;
    pthread_mutex_lock(&instances_lock);
    instance->next = instances;
    instances = instance;
    pthread_mutex_unlock(&instances_lock);
}

static Instance *find_instance(fmi2Component component)
{
    Instance *found = NULL;
    pthread_mutex_lock(&instances_lock);
    for (Instance *instance = instances; instance != NULL; instance = instance->next)
        if (instance->component == component) {
            found = instance;
            break;
        }
    pthread_mutex_unlock(&instances_lock);
    return found;
}

/* The logger pythonfmu calls. pythonfmu returns fmi2OK from every call whose Python returned (an
 * exception would be fmi2Fatal), so the slave refuses an illegal call (a set of an output, a fixed
 * parameter after initialization, a call out of the FMI state machine, a refused initialization) by
 * logging it with status fmi2Error: remembered here, the call then returns fmi2Error (end_call).
 * The message goes on to the host's logger as pythonfmu would pass it (only when the host turned
 * logging on, only its categories), as text: pythonfmu passes it as the format. */
static void relay_log(fmi2ComponentEnvironment environment, fmi2String name, fmi2Status status,
                      fmi2String category, fmi2String message, ...)
{
    Instance *instance = environment;
    if (status == fmi2Error || status == fmi2Fatal) instance->error_logged = 1;
    if (!instance->host_logging || instance->callbacks.logger == NULL) return;
    if (instance->categories > 0) {
        size_t i = 0;
        while (i < instance->categories && (category == NULL || strcmp(instance->category[i], category) != 0)) i++;
        if (i == instance->categories) return;
    }
    instance->callbacks.logger(instance->callbacks.componentEnvironment, name, status, category, "%s",
                               message != NULL ? message : "");
}

static void set_host_logging(Instance *instance, fmi2Boolean loggingOn, size_t n, const fmi2String categories[])
{
    instance->host_logging = loggingOn ? 1 : 0;
    instance->categories = 0;
    if (!loggingOn || categories == NULL) return;
    for (size_t i = 0; i < n && instance->categories < MAX_CATEGORIES; i++)
        if (categories[i] != NULL)
            snprintf(instance->category[instance->categories++], CATEGORY_SIZE, "%s", categories[i]);
}

/* Before a forwarded call: nothing logged yet. (Calls on one instance are not concurrent, FMI 2.0 2.1.4.) */
static Instance *begin_call(fmi2Component component)
{
    Instance *instance = find_instance(component);
    if (instance != NULL) instance->error_logged = 0;
    return instance;
}

/* After it: fmi2OK becomes fmi2Error where the slave logged an error (relay_log). */
static fmi2Status end_call(Instance *instance, fmi2Status status)
{
    return status == fmi2OK && instance != NULL && instance->error_logged ? fmi2Error : status;
}

static void forget_instance(fmi2Component component)
{
    pthread_mutex_lock(&instances_lock);
    for (Instance **link = &instances; *link != NULL; link = &(*link)->next) {
        if ((*link)->component == component) {
            Instance *gone = *link;
            *link = gone->next;
            free(gone);
            break;
        }
    }
    pthread_mutex_unlock(&instances_lock);
}

/* After fmi2Fatal, pythonfmu has already released the instance's Python objects (its
 * handle_py_exception calls cleanPyObject) but keeps the pointers, and its
 * fmi2FreeInstance releases them again: measured, the slave class lost one reference
 * per fatal instance freed (9 -> 8 at the fatal, -> 7 at the free), and any later call
 * would use the freed Python instance. So after a fatal nothing more reaches pythonfmu
 * for that instance: calls return fmi2Fatal, and fmi2FreeInstance only forgets it (the
 * small C++ object is leaked; its Python objects were freed at the fatal). */
/* How many instances ever went fatal: until one does, no call needs the lookup (or the lock). */
static int fatal_instances = 0;

static int is_fatal(fmi2Component component)
{
    int fatal = 0;
    if (__atomic_load_n(&fatal_instances, __ATOMIC_ACQUIRE) == 0) return 0;
    pthread_mutex_lock(&instances_lock);
    for (Instance *instance = instances; instance != NULL; instance = instance->next)
        if (instance->component == component) {
            fatal = instance->fatal;
            break;
        }
    pthread_mutex_unlock(&instances_lock);
    return fatal;
}

static fmi2Status fatal_guard(fmi2Component component, fmi2Status status)
{
    if (status == fmi2Fatal) {
        pthread_mutex_lock(&instances_lock);
        for (Instance *instance = instances; instance != NULL; instance = instance->next)
            if (instance->component == component) instance->fatal = 1;
        __atomic_add_fetch(&fatal_instances, 1, __ATOMIC_RELEASE);
        pthread_mutex_unlock(&instances_lock);
    }
    return status;
}

/* An error message to the instance's logger (category logStatusError). */
static void log_to_host(fmi2Component component, const char *format, ...)
{
    char message[MESSAGE_SIZE];
    va_list arguments;
    va_start(arguments, format);
    vsnprintf(message, sizeof message, format, arguments);
    va_end(arguments);
    pthread_mutex_lock(&instances_lock);
    for (Instance *instance = instances; instance != NULL; instance = instance->next) {
        if (instance->component == component && instance->callbacks.logger != NULL) {
            instance->callbacks.logger(instance->callbacks.componentEnvironment, instance->name, fmi2Error,
                                       "logStatusError", "%s", message);
            break;
        }
    }
    pthread_mutex_unlock(&instances_lock);
}

/* Whether text is valid UTF-8 as Python decodes it (no overlong forms, surrogates or values past
 * U+10FFFF); if not, *offset is the first bad byte. */
static int valid_utf8(const unsigned char *text, size_t *offset)
{
    size_t i = 0;
    while (text[i] != 0) {
        unsigned char lead = text[i];
        size_t length;
        unsigned int code, minimum;
        if (lead < 0x80) { i++; continue; }
        else if ((lead & 0xE0) == 0xC0) { length = 2; code = lead & 0x1F; minimum = 0x80; }
        else if ((lead & 0xF0) == 0xE0) { length = 3; code = lead & 0x0F; minimum = 0x800; }
        else if ((lead & 0xF8) == 0xF0) { length = 4; code = lead & 0x07; minimum = 0x10000; }
        else { *offset = i; return 0; }
        for (size_t k = 1; k < length; k++) {
            if ((text[i + k] & 0xC0) != 0x80) { *offset = i; return 0; }
            code = (code << 6) | (text[i + k] & 0x3F);
        }
        if (code < minimum || code > 0x10FFFF || (code >= 0xD800 && code <= 0xDFFF)) { *offset = i; return 0; }
        i += length;
    }
    return 1;
}

const char *fmi2GetTypesPlatform(void) { return READY ? real.fmi2GetTypesPlatform() : fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return READY ? real.fmi2GetVersion() : fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    if (READY) {
        Instance *instance = calloc(1, sizeof *instance);
        if (instance == NULL) {
            if (functions != NULL && functions->logger != NULL)
                functions->logger(functions->componentEnvironment, instanceName, fmi2Error, "logStatusError", "%s",
                                  "fmi2Instantiate: out of memory");
            return NULL;
        }
        if (functions != NULL) instance->callbacks = instance->relayed = *functions;
        instance->relayed.logger = relay_log;
        instance->relayed.componentEnvironment = instance;
        snprintf(instance->name, sizeof instance->name, "%s", instanceName != NULL ? instanceName : "");
        set_host_logging(instance, loggingOn, 0, NULL);
        /* pythonfmu logs only with logging on: always on, relay_log filters as the host asked */
        fmi2Component component = real.fmi2Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation,
                                                       &instance->relayed, visible, fmi2True);
        restore_host_interrupt();
        if (component == NULL) {
            free(instance);
            return NULL;
        }
        remember_instance(instance, component);
        return component;
    }
    if (functions != NULL && functions->logger != NULL)
        functions->logger(functions->componentEnvironment, instanceName, fmi2Error, "logStatusError", "%s", failure);
    fprintf(stderr, "%s: %s\n", instanceName != NULL ? instanceName : "FMU", failure);
    return NULL;
}

void fmi2FreeInstance(fmi2Component c)
{
    int fatal = is_fatal(c);
    if (READY && !fatal) real.fmi2FreeInstance(c); /* (first: it may still log, through the instance's relay) */
    forget_instance(c);
}

/* Checked here because pythonfmu converts each string to Python before any slave code
 * runs: invalid UTF-8 failed there with a misleading "object has no attribute
 * 'set_string'" and fmi2Fatal. Refused here with fmi2Error, the instance unchanged. */
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{
    if (!READY) return fmi2Error;
    if (is_fatal(c)) return fmi2Fatal;
    for (size_t i = 0; i < nvr; i++) {
        size_t offset;
        if (value[i] != NULL && !valid_utf8((const unsigned char *)value[i], &offset)) {
            log_to_host(c, "fmi2SetString refused: the value for value reference %u is not valid UTF-8 (byte 0x%02x "
                           "at offset %zu); FMI strings are UTF-8. Nothing was changed.",
                        (unsigned)vr[i], (unsigned char)value[i][offset], offset);
            return fmi2Error;
        }
    }
    Instance *instance = begin_call(c);
    return end_call(instance, fatal_guard(c, real.fmi2SetString(c, vr, nvr, value)));
}

/* The host's logging switch is kept here (relay_log filters by it); pythonfmu's stays on. */
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[])
{
    if (!READY) return fmi2Error;
    if (is_fatal(c)) return fmi2Fatal;
    Instance *instance = begin_call(c);
    if (instance != NULL) set_host_logging(instance, loggingOn, nCategories, categories);
    return end_call(instance, fatal_guard(c, real.fmi2SetDebugLogging(c, fmi2True, 0, NULL)));
}

/* The forwarders of every call that takes an instance: fmi2Error when nothing could be loaded,
 * fmi2Fatal without calling pythonfmu once the instance went fatal, fmi2Error for a call the slave
 * refused by logging an error (end_call). */
#define FORWARD(name, parameters, arguments)                            \
    fmi2Status name parameters                                          \
    {                                                                   \
        if (!READY) return fmi2Error;                                   \
        if (is_fatal(c)) return fmi2Fatal;                              \
        Instance *instance = begin_call(c);                             \
        return end_call(instance, fatal_guard(c, real.name arguments)); \
    }

FORWARD(fmi2SetupExperiment, (fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                              fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime),
        (c, toleranceDefined, tolerance, startTime, stopTimeDefined, stopTime))
fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    if (!READY) return fmi2Error;
    if (is_fatal(c)) return fmi2Fatal;
    Instance *instance = begin_call(c);
    fmi2Status status = end_call(instance, fatal_guard(c, real.fmi2EnterInitializationMode(c)));
    if (instance != NULL) instance->initializing = status == fmi2OK;
    return status;
}

/* In initialization mode, forwarded with pythonfmu's status: a refused initialization (a parameter's
 * value refused) returns fmi2OK, logged with fmi2Error, and the refusal reaches the host as
 * fmi2Discard at the first step. libcosim (libcosimpy 0.0.6) aborted the host process on an fmi2Error
 * from this call (measured 2026-12-18: SIGABRT in simulate_until), while it stops cleanly on a refused
 * step. Out of it (no fmi2EnterInitializationMode before, a second exit, after fmi2Terminate) the slave
 * refuses the call and it returns fmi2Error, as every call out of the FMI state machine. */
fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    if (!READY) return fmi2Error;
    if (is_fatal(c)) return fmi2Fatal;
    Instance *instance = begin_call(c);
    int initializing = instance != NULL && instance->initializing;
    if (instance != NULL) instance->initializing = 0;
    fmi2Status status = fatal_guard(c, real.fmi2ExitInitializationMode(c));
    return initializing ? status : end_call(instance, status);
}

/* These leave initialization mode too (a host may terminate or reset an instance it never took out of it). */
#define FORWARD_LEAVING_INITIALIZATION(name)                      \
    fmi2Status name(fmi2Component c)                              \
    {                                                             \
        if (!READY) return fmi2Error;                             \
        if (is_fatal(c)) return fmi2Fatal;                        \
        Instance *instance = begin_call(c);                       \
        if (instance != NULL) instance->initializing = 0;         \
        return end_call(instance, fatal_guard(c, real.name(c)));  \
    }

FORWARD_LEAVING_INITIALIZATION(fmi2Terminate)
FORWARD_LEAVING_INITIALIZATION(fmi2Reset)
FORWARD(fmi2GetReal, (fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]),
        (c, vr, nvr, value))
FORWARD(fmi2GetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]),
        (c, vr, nvr, value))
FORWARD(fmi2GetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]),
        (c, vr, nvr, value))
FORWARD(fmi2GetString, (fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]),
        (c, vr, nvr, value))
FORWARD(fmi2SetReal, (fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]),
        (c, vr, nvr, value))
FORWARD(fmi2SetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]),
        (c, vr, nvr, value))
FORWARD(fmi2SetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]),
        (c, vr, nvr, value))
FORWARD(fmi2GetFMUstate, (fmi2Component c, fmi2FMUstate *FMUstate), (c, FMUstate))
FORWARD(fmi2SetFMUstate, (fmi2Component c, fmi2FMUstate FMUstate), (c, FMUstate))
FORWARD(fmi2FreeFMUstate, (fmi2Component c, fmi2FMUstate *FMUstate), (c, FMUstate))
FORWARD(fmi2SerializedFMUstateSize, (fmi2Component c, fmi2FMUstate FMUstate, size_t *size), (c, FMUstate, size))
FORWARD(fmi2SerializeFMUstate, (fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size),
        (c, FMUstate, serializedState, size))
FORWARD(fmi2DeSerializeFMUstate, (fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                  fmi2FMUstate *FMUstate), (c, serializedState, size, FMUstate))
FORWARD(fmi2GetDirectionalDerivative, (fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                       const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                       const fmi2Real dvKnown[], fmi2Real dvUnknown[]),
        (c, vUnknown_ref, nUnknown, vKnown_ref, nKnown, dvKnown, dvUnknown))
FORWARD(fmi2SetRealInputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                      const fmi2Integer order[], const fmi2Real value[]),
        (c, vr, nvr, order, value))
FORWARD(fmi2GetRealOutputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], fmi2Real value[]),
        (c, vr, nvr, order, value))
FORWARD(fmi2DoStep, (fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                     fmi2Boolean noSetFMUStatePriorToCurrentPoint),
        (c, currentCommunicationPoint, communicationStepSize, noSetFMUStatePriorToCurrentPoint))
FORWARD(fmi2CancelStep, (fmi2Component c), (c))
FORWARD(fmi2GetStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Status *value), (c, s, value))
FORWARD(fmi2GetRealStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Real *value), (c, s, value))
FORWARD(fmi2GetIntegerStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Integer *value), (c, s, value))
FORWARD(fmi2GetBooleanStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value), (c, s, value))
FORWARD(fmi2GetStringStatus, (fmi2Component c, const fmi2StatusKind s, fmi2String *value), (c, s, value))
