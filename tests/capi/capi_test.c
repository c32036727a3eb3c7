/*
 * A C host written against autograsp.h only (the header of this ABI
 * version: opaque options, ag_policy_load): it reproduces the `tiny`
 * fixture, sets every option (the nice level of the CPU workers read back
 * from /proc), is refused by ag_policy_load for an ABI version newer than
 * the library's, provokes every documented status (AG_ERR_HANDLE on double close,
 * use after close and double free; AG_ERR_BUSY from two threads on one
 * handle), runs the temporal ensemble on a hand-computed example and
 * repeats open/infer/close.
 *
 * Usage: capi_test CHECKPOINT DIR REPEATS [no-gpu-probe]
 *   DIR holds frame.bin (uint8), proprio.bin, latent.bin and expected.bin
 *   (little-endian float32) and garbage.safetensors, written by
 *   tests/capi.rs. The actions are written to DIR/actions.bin.
 * Exit 0 when every check passes; otherwise 1 with the failed check on
 * stderr. Built and run by tests/capi.rs.
 */
#define _DEFAULT_SOURCE /* getpriority, opendir under -std=c11 */
#include "autograsp.h"

#include <dirent.h>
#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <sys/resource.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int failures = 0;

#define CHECK(cond, ...)                                                  \
  do {                                                                    \
    if (!(cond)) {                                                        \
      fprintf(stderr, "FAIL %s:%d: %s: ", __FILE__, __LINE__, #cond);     \
      fprintf(stderr, __VA_ARGS__);                                       \
      fprintf(stderr, " (last error: \"%s\")\n", ag_last_error());        \
      failures++;                                                         \
    }                                                                     \
  } while (0)

#define EXPECT_STATUS(call, want)                                         \
  do {                                                                    \
    ag_status got_ = (call);                                              \
    CHECK(got_ == (want), "%s returned %d, expected %d", #call, (int)got_, \
          (int)(want));                                                   \
  } while (0)

/* A failed call leaves a message containing `part`. */
#define EXPECT_MESSAGE(part)                                              \
  CHECK(strstr(ag_last_error(), (part)) != NULL, "message lacks \"%s\"", (part))

static void *read_file(const char *dir, const char *name, size_t *len) {
  char path[4096];
  snprintf(path, sizeof path, "%s/%s", dir, name);
  FILE *f = fopen(path, "rb");
  if (!f) {
    fprintf(stderr, "cannot open %s\n", path);
    exit(1);
  }
  fseek(f, 0, SEEK_END);
  long n = ftell(f);
  fseek(f, 0, SEEK_SET);
  void *buf = malloc(n > 0 ? (size_t)n : 1);
  if (!buf || fread(buf, 1, (size_t)n, f) != (size_t)n) {
    fprintf(stderr, "cannot read %s\n", path);
    exit(1);
  }
  fclose(f);
  *len = (size_t)n;
  return buf;
}

static void write_file(const char *dir, const char *name, const void *data, size_t len) {
  char path[4096];
  snprintf(path, sizeof path, "%s/%s", dir, name);
  FILE *f = fopen(path, "wb");
  if (!f || fwrite(data, 1, len, f) != len || fclose(f) != 0) {
    fprintf(stderr, "cannot write %s\n", path);
    exit(1);
  }
}

typedef struct inputs {
  uint8_t *frame;
  size_t frame_len;
  float *proprio, *latent, *expected;
  size_t proprio_len, latent_len, expected_len;
} inputs;

/* CPU options: `threads` workers on `isa` (NULL: the fastest this CPU has). */
static ag_options *cpu_options(uint32_t threads, const char *isa) {
  ag_options *o = NULL;
  EXPECT_STATUS(ag_options_new(&o), AG_OK);
  EXPECT_STATUS(ag_options_set_device(o, AG_DEVICE_CPU), AG_OK);
  EXPECT_STATUS(ag_options_set_cpu_threads(o, threads), AG_OK);
  EXPECT_STATUS(ag_options_set_cpu_isa(o, isa), AG_OK);
  return o;
}

/* A CPU handle on `isa` (NULL: the fastest this CPU has). */
static ag_policy *open_cpu_isa(const char *checkpoint, uint32_t threads, const char *isa) {
  ag_options *o = cpu_options(threads, isa);
  ag_policy *p = NULL;
  EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION, checkpoint, o, &p), AG_OK);
  CHECK(p != NULL, "open gave a handle");
  /* The policy keeps its own copy: the options may go at once. */
  EXPECT_STATUS(ag_options_free(o), AG_OK);
  return p;
}

static ag_policy *open_cpu(const char *checkpoint, uint32_t threads) {
  return open_cpu_isa(checkpoint, threads, NULL);
}

static ag_status infer(ag_policy *p, const inputs *in, float *actions, size_t actions_len) {
  return ag_policy_infer(p, in->frame, in->frame_len, in->proprio, in->proprio_len, in->latent,
                         in->latent_len, actions, actions_len);
}

/* max |got - want| / max |want|, the project's fixture tolerance. */
static double rel_err(const float *got, const float *want, size_t n) {
  double err = 0, scale = 0;
  for (size_t i = 0; i < n; i++) {
    if (!isfinite(got[i])) return INFINITY;
    double d = fabs((double)got[i] - (double)want[i]);
    if (d > err) err = d;
    if (fabs(want[i]) > scale) scale = fabs(want[i]);
  }
  return scale > 0 ? err / scale : err;
}

/* One step on the fixture's inputs into `actions` (expected_len values),
 * checked against the fixture's expected actions. */
static void infer_fixture(ag_policy *p, const inputs *in, const char *label, float *actions) {
  size_t k = in->expected_len;
  EXPECT_STATUS(infer(p, in, actions, k), AG_OK);
  double e = rel_err(actions, in->expected, k);
  printf("tiny fixture%s: max|err|/max|want| = %.2e\n", label, e);
  CHECK(e <= 1e-4, "fixture error%s %.3e", label, e);
}

static void test_defaults_and_version(const char *checkpoint) {
  CHECK(strlen(ag_version()) > 0, "version \"%s\"", ag_version());
  CHECK(ag_abi_version() == AG_ABI_VERSION, "library ABI %u, header %u", ag_abi_version(),
        (unsigned)AG_ABI_VERSION);
  EXPECT_STATUS(ag_policy_close(NULL), AG_OK);
  EXPECT_STATUS(ag_ensemble_free(NULL), AG_OK);
  EXPECT_STATUS(ag_options_free(NULL), AG_OK);
  EXPECT_STATUS(ag_options_new(NULL), AG_ERR_ARGUMENT);

  /* A header newer than the library (a larger AG_ABI_VERSION) is refused
   * before anything else is read; so is 0. */
  ag_policy *p = (ag_policy *)&p;
  EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION + 1, checkpoint, NULL, &p), AG_ERR_VERSION);
  EXPECT_MESSAGE("this host was built against autograsp.h ABI version");
  CHECK(p == NULL, "no handle after a version refusal");
  EXPECT_STATUS(ag_policy_load(0, checkpoint, NULL, &p), AG_ERR_VERSION);
  EXPECT_MESSAGE("ABI version 0");

  /* Each setter refuses a bad value at once, naming the option, and
   * leaves the options usable. */
  ag_options *o = NULL;
  EXPECT_STATUS(ag_options_new(&o), AG_OK);
  EXPECT_STATUS(ag_options_set_device(o, 7), AG_ERR_ARGUMENT);
  EXPECT_MESSAGE("`device`: 7");
  EXPECT_STATUS(ag_options_set_cpu_threads(o, AG_MAX_CPU_THREADS + 1), AG_ERR_ARGUMENT);
  EXPECT_MESSAGE("cpu_threads");
  EXPECT_STATUS(ag_options_set_cpu_isa(o, "sse9"), AG_ERR_ARGUMENT);
  EXPECT_MESSAGE("\"sse9\"");
  EXPECT_STATUS(ag_options_set_cpu_nice(o, -21), AG_ERR_ARGUMENT);
  EXPECT_MESSAGE("cpu_nice");
  EXPECT_STATUS(ag_options_set_cpu_nice(o, 20), AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_options_set_device(o, AG_DEVICE_CPU), AG_OK);
  EXPECT_STATUS(ag_options_set_adapter(o, NULL), AG_OK);
  EXPECT_STATUS(ag_options_set_force_f32(o, false), AG_OK);
  EXPECT_STATUS(ag_options_set_cpu_isa(o, NULL), AG_OK);
  CHECK(strcmp(ag_last_error(), "") == 0, "success clears the message");
  /* Freed options are a dead handle, for the setters and for the load. */
  EXPECT_STATUS(ag_options_free(o), AG_OK);
  EXPECT_STATUS(ag_options_free(o), AG_ERR_HANDLE);
  EXPECT_STATUS(ag_options_set_cpu_yield(o, true), AG_ERR_HANDLE);
  EXPECT_MESSAGE("not a live handle");
  EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION, checkpoint, o, &p), AG_ERR_HANDLE);
  CHECK(p == NULL, "no handle");
  /* NULL options are an argument error for a setter (NULL is the
   * defaults only for ag_policy_load). */
  EXPECT_STATUS(ag_options_set_cpu_yield(NULL, true), AG_ERR_ARGUMENT);
}

/* The nice level of this process's threads named `prefix`*: -100 when
 * there is none, -200 when they differ. */
static int workers_nice(const char *prefix) {
  DIR *d = opendir("/proc/self/task");
  if (!d) return -100;
  int found = -100;
  struct dirent *e;
  while ((e = readdir(d)) != NULL) {
    if (e->d_name[0] == '.') continue;
    char path[512], comm[64] = "";
    snprintf(path, sizeof path, "/proc/self/task/%s/comm", e->d_name);
    FILE *f = fopen(path, "r");
    if (!f) continue;
    if (!fgets(comm, sizeof comm, f)) comm[0] = 0;
    fclose(f);
    if (strncmp(comm, prefix, strlen(prefix)) != 0) continue;
    errno = 0;
    int nice = getpriority(PRIO_PROCESS, (id_t)atoi(e->d_name));
    if (errno != 0) continue;
    found = (found == -100 || found == nice) ? nice : -200;
  }
  closedir(d);
  return found;
}

/* The scheduling options of issue 19 (the CLI's --cpu-yield and
 * --inference-nice): a yielding pool of 2 workers at nice 7 gives the
 * fixture's actions, and its workers run at nice 7. (A positive level is
 * always allowed; a negative one needs CAP_SYS_NICE.) */
static void test_scheduling_options(const char *checkpoint, const inputs *in) {
  ag_options *o = cpu_options(2, NULL);
  EXPECT_STATUS(ag_options_set_cpu_yield(o, true), AG_OK);
  EXPECT_STATUS(ag_options_set_cpu_nice(o, 7), AG_OK);
  ag_policy *p = NULL;
  EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION, checkpoint, o, &p), AG_OK);
  EXPECT_STATUS(ag_options_free(o), AG_OK);
  if (!p) return;
  float *actions = calloc(in->expected_len, sizeof(float));
  infer_fixture(p, in, " (yielding workers at nice 7)", actions);
  int nice = workers_nice("autograsp-cpu-");
  CHECK(nice == 7, "the CPU workers' nice level is %d, expected 7", nice);
  free(actions);
  EXPECT_STATUS(ag_policy_close(p), AG_OK);
}

static void test_fixture(const char *checkpoint, const char *dir, const inputs *in) {
  ag_policy *p = open_cpu(checkpoint, 2);
  if (!p) return;
  CHECK(strcmp(ag_last_error(), "") == 0, "success clears the message");
  ag_config c;
  EXPECT_STATUS(ag_policy_config(p, &c), AG_OK);
  CHECK((size_t)c.image_height * c.image_width * 3 == in->frame_len, "frame size");
  CHECK((size_t)c.history * (c.joints + c.forces) == in->proprio_len, "proprio size");
  CHECK(c.latent_dim == in->latent_len, "latent size");
  CHECK((size_t)c.chunk * c.joints == in->expected_len, "actions size");

  /* ag_policy_device behaves like snprintf. */
  /* Room for the device string with the CPU kernels it names. */
  char name[512];
  size_t n = ag_policy_device(p, name, sizeof name);
  CHECK(n == strlen(name) && strncmp(name, "cpu (2 threads", 14) == 0, "device \"%s\"", name);
  CHECK(ag_policy_device(p, NULL, 0) == n, "length without a buffer");
  char small[4] = "xxx";
  CHECK(ag_policy_device(p, small, sizeof small) == n && strcmp(small, "cpu") == 0,
        "truncated to \"%s\"", small);
  CHECK(ag_policy_device(NULL, name, sizeof name) == 0, "NULL policy");
  EXPECT_MESSAGE("`policy` is NULL");

  size_t k = in->expected_len;
  float *actions = calloc(k, sizeof(float));
  infer_fixture(p, in, "", actions);
  write_file(dir, "actions.bin", actions, k * sizeof(float));
  EXPECT_STATUS(ag_policy_close(p), AG_OK);

  /* The closed handle is dead: every use is AG_ERR_HANDLE, not a crash. */
  EXPECT_STATUS(ag_policy_close(p), AG_ERR_HANDLE);
  EXPECT_MESSAGE("not a live handle");
  EXPECT_STATUS(infer(p, in, actions, k), AG_ERR_HANDLE);
  EXPECT_STATUS(ag_policy_config(p, &c), AG_ERR_HANDLE);
  CHECK(ag_policy_device(p, name, sizeof name) == 0, "device of a closed handle");
  /* A new handle never takes the closed one's value. */
  ag_policy *q = open_cpu(checkpoint, 1);
  CHECK(q != p, "a closed handle's value is not reused");
  EXPECT_STATUS(infer(p, in, actions, k), AG_ERR_HANDLE);
  EXPECT_STATUS(ag_policy_close(q), AG_OK);
  free(actions);
}

/* cpu_isa = "portable" (every CPU has it): the fixture on the
 * portable path, and the device string names it. */
static void test_cpu_isa(const char *checkpoint, const inputs *in) {
  ag_policy *p = open_cpu_isa(checkpoint, 1, "portable");
  if (!p) return;
  char name[512];
  ag_policy_device(p, name, sizeof name);
  CHECK(strstr(name, "portable") != NULL, "device \"%s\" names the portable path", name);
  float *actions = calloc(in->expected_len, sizeof(float));
  infer_fixture(p, in, " on cpu_isa \"portable\"", actions);
  free(actions);
  ag_policy_close(p);
}

static int gpu_probe = 1;

static void test_policy_errors(const char *checkpoint, const char *dir, const inputs *in) {
  ag_policy *p = NULL;
  ag_options *o = cpu_options(1, NULL);

  /* AG_ERR_ARGUMENT at load. */
  EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION, NULL, o, &p), AG_ERR_ARGUMENT);
  EXPECT_MESSAGE("checkpoint_path");
  CHECK(p == NULL, "no handle");
  EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION, checkpoint, o, NULL), AG_ERR_ARGUMENT);
  EXPECT_MESSAGE("`out` is NULL");
  /* An instruction set this CPU cannot run is refused at load ("neon" on
   * x86-64, "avx2" on aarch64). */
#if defined(__x86_64__)
  EXPECT_STATUS(ag_options_set_cpu_isa(o, "neon"), AG_OK);
#else
  EXPECT_STATUS(ag_options_set_cpu_isa(o, "avx2"), AG_OK);
#endif
  EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION, checkpoint, o, &p), AG_ERR_ARGUMENT);
  EXPECT_MESSAGE("cpu_isa");
  EXPECT_STATUS(ag_options_set_cpu_isa(o, NULL), AG_OK);
  CHECK(p == NULL, "no handle after a refused load");

  /* AG_ERR_CHECKPOINT: a missing file names the path; garbage fails. */
  char missing[4096], garbage[4096];
  snprintf(missing, sizeof missing, "%s/no-such-checkpoint.safetensors", dir);
  EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION, missing, o, &p), AG_ERR_CHECKPOINT);
  EXPECT_MESSAGE(missing);
  snprintf(garbage, sizeof garbage, "%s/garbage.safetensors", dir);
  EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION, garbage, o, &p), AG_ERR_CHECKPOINT);
  EXPECT_MESSAGE("garbage.safetensors");
  CHECK(p == NULL, "no handle");
  /* A FIFO (no writer) is refused at once, before any read, not waited on. */
  char fifo[4096];
  snprintf(fifo, sizeof fifo, "%s/pipe.safetensors", dir);
  EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION, fifo, o, &p), AG_ERR_CHECKPOINT);
  EXPECT_MESSAGE("is a named pipe (FIFO), not a regular file");
  EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION, dir, o, &p), AG_ERR_CHECKPOINT);
  EXPECT_MESSAGE("is a directory");
  CHECK(p == NULL, "no handle");
  /* The message is one line whatever the path holds. */
  char evil[4096];
  snprintf(evil, sizeof evil, "%s/no\nsuch\x1b[2J.safetensors", dir);
  EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION, evil, o, &p), AG_ERR_CHECKPOINT);
  EXPECT_MESSAGE("no\\nsuch\\x1b[2J.safetensors");
  CHECK(strchr(ag_last_error(), '\n') == NULL && strchr(ag_last_error(), 0x1b) == NULL,
        "no raw control character");

  /* AG_ERR_DEVICE: a GPU adapter that does not exist (or a CPU-only build). */
  if (gpu_probe) {
    EXPECT_STATUS(ag_options_set_device(o, AG_DEVICE_GPU), AG_OK);
    EXPECT_STATUS(ag_options_set_adapter(o, "no-such-adapter-anywhere"), AG_OK);
    EXPECT_STATUS(ag_policy_load(AG_ABI_VERSION, checkpoint, o, &p), AG_ERR_DEVICE);
    CHECK(strlen(ag_last_error()) > 0, "a message");
    printf("AG_DEVICE_GPU with a missing adapter: %s\n", ag_last_error());
    CHECK(p == NULL, "no handle");
  }
  EXPECT_STATUS(ag_options_free(o), AG_OK);

  p = open_cpu(checkpoint, 1);
  if (!p) return;
  size_t k = in->expected_len;
  float *actions = calloc(k, sizeof(float));
  float *good = calloc(k, sizeof(float));
  EXPECT_STATUS(infer(p, in, good, k), AG_OK);

  /* AG_ERR_ARGUMENT at config and infer. */
  ag_config c;
  EXPECT_STATUS(ag_policy_config(NULL, &c), AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_policy_config(p, NULL), AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_policy_infer(NULL, in->frame, in->frame_len, in->proprio, in->proprio_len,
                                in->latent, in->latent_len, actions, k),
                AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_policy_infer(p, NULL, in->frame_len, in->proprio, in->proprio_len, in->latent,
                                in->latent_len, actions, k),
                AG_ERR_ARGUMENT);
  EXPECT_MESSAGE("frame_rgb8");
  EXPECT_STATUS(ag_policy_infer(p, in->frame, in->frame_len - 1, in->proprio, in->proprio_len,
                                in->latent, in->latent_len, actions, k),
                AG_ERR_ARGUMENT);
  EXPECT_MESSAGE("expected");
  EXPECT_STATUS(ag_policy_infer(p, in->frame, in->frame_len, in->proprio, in->proprio_len + 1,
                                in->latent, in->latent_len, actions, k),
                AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_policy_infer(p, in->frame, in->frame_len, in->proprio, in->proprio_len, NULL,
                                in->latent_len, actions, k),
                AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_policy_infer(p, in->frame, in->frame_len, in->proprio, in->proprio_len,
                                in->latent, in->latent_len, NULL, k),
                AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_policy_infer(p, in->frame, in->frame_len, in->proprio, in->proprio_len,
                                in->latent, in->latent_len, actions, k - 1),
                AG_ERR_ARGUMENT);

  /* AG_ERR_INPUT: NaN and infinity in the inputs. */
  float *bad = malloc(in->proprio_len * sizeof(float));
  memcpy(bad, in->proprio, in->proprio_len * sizeof(float));
  bad[3] = NAN;
  EXPECT_STATUS(ag_policy_infer(p, in->frame, in->frame_len, bad, in->proprio_len, in->latent,
                                in->latent_len, actions, k),
                AG_ERR_INPUT);
  EXPECT_MESSAGE("proprio");
  float *bad_latent = calloc(in->latent_len, sizeof(float));
  bad_latent[0] = INFINITY;
  EXPECT_STATUS(ag_policy_infer(p, in->frame, in->frame_len, in->proprio, in->proprio_len,
                                bad_latent, in->latent_len, actions, k),
                AG_ERR_INPUT);
  EXPECT_MESSAGE("latent");

  /* AG_ERR_INFERENCE: finite inputs near FLT_MAX overflow inside the model. */
  for (size_t i = 0; i < in->proprio_len; i++) bad[i] = 3e38f;
  for (size_t i = 0; i < k; i++) actions[i] = -1234.5f;
  EXPECT_STATUS(ag_policy_infer(p, in->frame, in->frame_len, bad, in->proprio_len, in->latent,
                                in->latent_len, actions, k),
                AG_ERR_INFERENCE);
  EXPECT_MESSAGE("non-finite output");
  CHECK(actions[0] == -1234.5f, "actions untouched on failure");

  /* Every refusal left the handle usable: the same result as before. */
  EXPECT_STATUS(infer(p, in, actions, k), AG_OK);
  CHECK(memcmp(actions, good, k * sizeof(float)) == 0, "same actions after refusals");
  CHECK(strcmp(ag_last_error(), "") == 0, "success clears the message");

  /* AG_ERR_INTERNAL is a caught panic: no valid call provokes it here; the
   * Rust unit tests of engine/capi check the guard. */
  free(bad);
  free(bad_latent);
  free(actions);
  free(good);
  EXPECT_STATUS(ag_policy_close(p), AG_OK);
}

static int close_to(float a, float b) { return fabsf(a - b) < 1e-5f; }

/* k = 3, J = 2, m = ln 2: weights 1, 1/2, 1/4 before normalisation. */
static void test_ensemble(void) {
  ag_ensemble *e = NULL;
  float out[2] = {0, 0};
  EXPECT_STATUS(ag_ensemble_new(-0.01f, 3, 2, &e), AG_ERR_ARGUMENT);
  EXPECT_MESSAGE("m -0.01");
  EXPECT_STATUS(ag_ensemble_new(NAN, 3, 2, &e), AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_ensemble_new(INFINITY, 3, 2, &e), AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_ensemble_new(0.01f, 0, 2, &e), AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_ensemble_new(0.01f, 3, 0, &e), AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_ensemble_new(0.01f, 100000, 100000, &e), AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_ensemble_new(0.01f, 3, 2, NULL), AG_ERR_ARGUMENT);
  CHECK(e == NULL, "no handle");

  EXPECT_STATUS(ag_ensemble_new(0.69314718f, 3, 2, &e), AG_OK);
  if (!e) return;
  EXPECT_STATUS(ag_ensemble_command(e, 0, out, 2), AG_ERR_EMPTY);
  EXPECT_MESSAGE("no chunk");

  const float c0[6] = {0, 10, 1, 11, 2, 12};
  const float c1[6] = {4, 20, 5, 21, 6, 22};
  const float c2[6] = {8, 40, 9, 41, 10, 42};
  const float nan_chunk[6] = {0, 0, NAN, 0, 0, 0};
  EXPECT_STATUS(ag_ensemble_push(NULL, 0, c0, 6), AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_ensemble_push(e, 0, NULL, 6), AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_ensemble_push(e, 0, c0, 5), AG_ERR_ARGUMENT);
  EXPECT_MESSAGE("expected 6 values, got 5");
  EXPECT_STATUS(ag_ensemble_push(e, 0, nan_chunk, 6), AG_ERR_ARGUMENT);
  EXPECT_MESSAGE("non-finite");
  EXPECT_STATUS(ag_ensemble_command(e, 0, out, 2), AG_ERR_EMPTY);

  EXPECT_STATUS(ag_ensemble_push(e, 0, c0, 6), AG_OK);
  EXPECT_STATUS(ag_ensemble_command(e, 0, out, 2), AG_OK);
  CHECK(out[0] == 0.0f && out[1] == 10.0f, "step 0: (%g, %g)", out[0], out[1]);
  EXPECT_STATUS(ag_ensemble_command(e, 0, out, 3), AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_ensemble_command(e, 0, NULL, 2), AG_ERR_ARGUMENT);
  EXPECT_STATUS(ag_ensemble_command(NULL, 0, out, 2), AG_ERR_ARGUMENT);

  /* Step 1: (1, 11) weight 1 and (4, 20) weight 1/2: (3/1.5, 21/1.5) = (2, 14). */
  EXPECT_STATUS(ag_ensemble_push(e, 1, c1, 6), AG_OK);
  EXPECT_STATUS(ag_ensemble_command(e, 1, out, 2), AG_OK);
  CHECK(close_to(out[0], 2.0f) && close_to(out[1], 14.0f), "step 1: (%g, %g)", out[0], out[1]);
  /* Step 2: (2, 12) w 1, (5, 21) w 1/2, (8, 40) w 1/4; total 7/4. */
  EXPECT_STATUS(ag_ensemble_push(e, 2, c2, 6), AG_OK);
  EXPECT_STATUS(ag_ensemble_command(e, 2, out, 2), AG_OK);
  CHECK(close_to(out[0], 6.5f / 1.75f) && close_to(out[1], 32.5f / 1.75f), "step 2: (%g, %g)",
        out[0], out[1]);
  /* Step 3: chunk 0 expired; (6, 22) w 1 and (9, 41) w 1/2. */
  EXPECT_STATUS(ag_ensemble_command(e, 3, out, 2), AG_OK);
  CHECK(close_to(out[0], 10.5f / 1.5f) && close_to(out[1], 42.5f / 1.5f), "step 3: (%g, %g)",
        out[0], out[1]);
  /* Step 5: no chunk covers it: hold the newest chunk's last action. */
  EXPECT_STATUS(ag_ensemble_command(e, 5, out, 2), AG_OK);
  CHECK(out[0] == 10.0f && out[1] == 42.0f, "step 5 holds: (%g, %g)", out[0], out[1]);
  EXPECT_STATUS(ag_ensemble_free(e), AG_OK);

  /* Double free and use after free: AG_ERR_HANDLE. */
  EXPECT_STATUS(ag_ensemble_free(e), AG_ERR_HANDLE);
  EXPECT_MESSAGE("not a live handle");
  EXPECT_STATUS(ag_ensemble_push(e, 6, c0, 6), AG_ERR_HANDLE);
  EXPECT_STATUS(ag_ensemble_command(e, 6, out, 2), AG_ERR_HANDLE);
  /* A policy's function refuses an ensemble's handle. */
  ag_ensemble *f = NULL;
  EXPECT_STATUS(ag_ensemble_new(0.01f, 3, 2, &f), AG_OK);
  EXPECT_STATUS(ag_policy_close((ag_policy *)f), AG_ERR_HANDLE);
  EXPECT_STATUS(ag_ensemble_free(f), AG_OK);
}

static void test_repeat(const char *checkpoint, const inputs *in, int repeats) {
  float *actions = calloc(in->expected_len, sizeof(float));
  for (int i = 0; i < repeats; i++) {
    ag_policy *p = open_cpu(checkpoint, 1);
    if (!p) break;
    EXPECT_STATUS(infer(p, in, actions, in->expected_len), AG_OK);
    EXPECT_STATUS(ag_policy_close(p), AG_OK);
    if (failures) break;
  }
  CHECK(rel_err(actions, in->expected, in->expected_len) <= 1e-4, "repeated result");
  free(actions);
  printf("open/infer/close repeated %d times\n", repeats);
}

/* Two handles on two threads at once: each gets the fixture's actions, and
 * each thread's last error is its own. */
typedef struct worker {
  const char *checkpoint;
  const inputs *in;
  int ok;
  int own_error;
} worker;

static void *work(void *arg) {
  worker *w = arg;
  ag_options *o = NULL;
  if (ag_options_new(&o) != AG_OK) return NULL;
  int set = ag_options_set_device(o, AG_DEVICE_CPU) == AG_OK &&
            ag_options_set_cpu_threads(o, 1) == AG_OK;
  ag_policy *p = NULL;
  ag_status loaded = ag_policy_load(AG_ABI_VERSION, w->checkpoint, o, &p);
  if (ag_options_free(o) != AG_OK || !set || loaded != AG_OK) return NULL;
  float *actions = calloc(w->in->expected_len, sizeof(float));
  int ok = 1;
  for (int i = 0; i < 3; i++) {
    ok &= infer(p, w->in, actions, w->in->expected_len) == AG_OK;
    ok &= rel_err(actions, w->in->expected, w->in->expected_len) <= 1e-4;
  }
  /* A refusal on this thread sets this thread's message only. */
  ok &= ag_policy_config(p, NULL) == AG_ERR_ARGUMENT;
  w->own_error = strstr(ag_last_error(), "`out` is NULL") != NULL;
  free(actions);
  ok &= ag_policy_close(p) == AG_OK;
  w->ok = ok;
  return NULL;
}

static void test_threads(const char *checkpoint, const inputs *in) {
  worker w[2] = {{checkpoint, in, 0, 0}, {checkpoint, in, 0, 0}};
  pthread_t t[2];
  ag_ensemble *e = NULL;
  EXPECT_STATUS(ag_ensemble_new(-1.0f, 3, 2, &e), AG_ERR_ARGUMENT); /* main's own error */
  for (int i = 0; i < 2; i++) CHECK(pthread_create(&t[i], NULL, work, &w[i]) == 0, "thread");
  for (int i = 0; i < 2; i++) pthread_join(t[i], NULL);
  for (int i = 0; i < 2; i++) {
    CHECK(w[i].ok, "thread %d: fixture on its own handle", i);
    CHECK(w[i].own_error, "thread %d: its own message", i);
  }
  EXPECT_MESSAGE("invalid ensemble parameters"); /* untouched by the workers */
}

/* Two threads on ONE handle at once: each call is AG_OK with exactly the
 * single-threaded actions, or AG_ERR_BUSY with the output untouched; the
 * threads keep stepping until one of them has been told AG_ERR_BUSY. */
typedef struct sharer {
  ag_policy *p;
  const inputs *in;
  const float *good;
  int calls, ok, busy, wrong;
  volatile int *seen_busy;
  pthread_mutex_t *seen_lock;
} sharer;

static int get_seen(sharer *s) {
  pthread_mutex_lock(s->seen_lock);
  int v = *s->seen_busy;
  pthread_mutex_unlock(s->seen_lock);
  return v;
}

static void *share(void *arg) {
  sharer *s = arg;
  size_t k = s->in->expected_len;
  float *actions = calloc(k, sizeof(float));
  while (!get_seen(s) && s->calls < 100000) {
    for (size_t i = 0; i < k; i++) actions[i] = -1234.5f;
    ag_status st = infer(s->p, s->in, actions, k);
    s->calls++;
    if (st == AG_OK) {
      s->ok++;
      s->wrong += memcmp(actions, s->good, k * sizeof(float)) != 0;
    } else if (st == AG_ERR_BUSY) {
      s->busy++;
      s->wrong += actions[0] != -1234.5f || strstr(ag_last_error(), "in use") == NULL;
      pthread_mutex_lock(s->seen_lock);
      *s->seen_busy = 1;
      pthread_mutex_unlock(s->seen_lock);
    } else {
      s->wrong++;
    }
  }
  free(actions);
  return NULL;
}

static void test_shared_handle(const char *checkpoint, const inputs *in) {
  ag_policy *p = open_cpu(checkpoint, 1);
  if (!p) return;
  size_t k = in->expected_len;
  float *good = calloc(k, sizeof(float));
  EXPECT_STATUS(infer(p, in, good, k), AG_OK);
  volatile int seen = 0;
  pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
  sharer s[2] = {{p, in, good, 0, 0, 0, 0, &seen, &lock}, {p, in, good, 0, 0, 0, 0, &seen, &lock}};
  pthread_t t[2];
  for (int i = 0; i < 2; i++) CHECK(pthread_create(&t[i], NULL, share, &s[i]) == 0, "thread");
  for (int i = 0; i < 2; i++) pthread_join(t[i], NULL);
  int busy = s[0].busy + s[1].busy;
  printf("one handle, two threads: %d + %d calls, %d AG_OK, %d AG_ERR_BUSY\n", s[0].calls,
         s[1].calls, s[0].ok + s[1].ok, busy);
  CHECK(busy > 0, "a second thread on a handle in use is told AG_ERR_BUSY");
  CHECK(s[0].wrong + s[1].wrong == 0, "%d calls with another status or other actions",
        s[0].wrong + s[1].wrong);
  /* The handle is intact afterwards. */
  float *again = calloc(k, sizeof(float));
  EXPECT_STATUS(infer(p, in, again, k), AG_OK);
  CHECK(memcmp(again, good, k * sizeof(float)) == 0, "same actions after the contention");
  free(again);
  free(good);
  EXPECT_STATUS(ag_policy_close(p), AG_OK);
}

int main(int argc, char **argv) {
  if (argc != 4 && !(argc == 5 && strcmp(argv[4], "no-gpu-probe") == 0)) {
    fprintf(stderr, "usage: %s CHECKPOINT DIR REPEATS [no-gpu-probe]\n", argv[0]);
    return 2;
  }
  gpu_probe = argc == 4;
  const char *checkpoint = argv[1], *dir = argv[2];
  int repeats = atoi(argv[3]);
  inputs in;
  size_t bytes;
  in.frame = read_file(dir, "frame.bin", &in.frame_len);
  in.proprio = read_file(dir, "proprio.bin", &bytes);
  in.proprio_len = bytes / sizeof(float);
  in.latent = read_file(dir, "latent.bin", &bytes);
  in.latent_len = bytes / sizeof(float);
  in.expected = read_file(dir, "expected.bin", &bytes);
  in.expected_len = bytes / sizeof(float);

  test_defaults_and_version(checkpoint);
  test_fixture(checkpoint, dir, &in);
  test_cpu_isa(checkpoint, &in);
  test_scheduling_options(checkpoint, &in);
  test_policy_errors(checkpoint, dir, &in);
  test_ensemble();
  test_threads(checkpoint, &in);
  test_shared_handle(checkpoint, &in);
  test_repeat(checkpoint, &in, repeats);

  free(in.frame);
  free(in.proprio);
  free(in.latent);
  free(in.expected);
  if (failures) {
    fprintf(stderr, "%d check(s) failed\n", failures);
    return 1;
  }
  printf("all checks passed (autograsp %s)\n", ag_version());
  return 0;
}
