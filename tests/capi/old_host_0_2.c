/*
 * A host built against the 0.2.0 header (tests/capi/autograsp-0.2.0.h,
 * the header as released: a caller-allocated 32-byte ag_options,
 * ag_options_default, ag_policy_open) and run with this library, as a
 * firmware host that updates libautograsp without being rebuilt.
 *
 * ag_options_default must write the 0.2.0 struct and nothing past it (a
 * heap block of exactly sizeof(ag_options), so valgrind sees any overrun,
 * and a stack struct followed by guard bytes); ag_policy_open must read
 * it as 0.2.0 did: the fixture's actions, the options' refusals, the
 * instruction set by name.
 *
 * Usage: old_host_0_2 CHECKPOINT DIR
 *   DIR holds frame.bin, proprio.bin, latent.bin and expected.bin (written
 *   by tests/capi.rs); the actions go to DIR/actions_0_2.bin.
 * Exit 0 when every check passes. Built and run by tests/capi.rs.
 */
#include "autograsp-0.2.0.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int failures = 0;

#define CHECK(cond, ...)                                              \
  do {                                                                \
    if (!(cond)) {                                                    \
      fprintf(stderr, "FAIL %s:%d: %s: ", __FILE__, __LINE__, #cond); \
      fprintf(stderr, __VA_ARGS__);                                   \
      fprintf(stderr, " (last error: \"%s\")\n", ag_last_error());    \
      failures++;                                                     \
    }                                                                 \
  } while (0)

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

int main(int argc, char **argv) {
  if (argc != 3) {
    fprintf(stderr, "usage: %s CHECKPOINT DIR\n", argv[0]);
    return 2;
  }
  const char *checkpoint = argv[1], *dir = argv[2];
  size_t frame_len, bytes;
  uint8_t *frame = read_file(dir, "frame.bin", &frame_len);
  float *proprio = read_file(dir, "proprio.bin", &bytes);
  size_t proprio_len = bytes / sizeof(float);
  float *latent = read_file(dir, "latent.bin", &bytes);
  size_t latent_len = bytes / sizeof(float);
  float *expected = read_file(dir, "expected.bin", &bytes);
  size_t k = bytes / sizeof(float);

  /* The defaults fill exactly the 0.2.0 struct. */
  CHECK(sizeof(ag_options) == 32, "the 0.2.0 struct is %zu bytes", sizeof(ag_options));
  ag_options *heap = malloc(sizeof(ag_options));
  memset(heap, 0xab, sizeof *heap);
  ag_options_default(heap);
  CHECK(heap->device == AG_DEVICE_AUTO && heap->adapter == NULL && heap->cpu_threads == 0 &&
            !heap->force_f32 && heap->cpu_isa == NULL,
        "defaults");
  free(heap);
  struct {
    ag_options o;
    unsigned char guard[32];
  } s;
  memset(&s, 0xab, sizeof s);
  ag_options_default(&s.o);
  for (size_t i = 0; i < sizeof s.guard; i++)
    CHECK(s.guard[i] == 0xab, "byte %zu past the struct was written", i);
  ag_options_default(NULL);

  /* Refusals as in 0.2.0. */
  ag_options o = s.o;
  ag_policy *p = NULL;
  o.device = (ag_device)7;
  CHECK(ag_policy_open(checkpoint, &o, &p) == AG_ERR_ARGUMENT && p == NULL, "device 7");
  CHECK(strstr(ag_last_error(), "device") != NULL, "message names the device");
  o.device = AG_DEVICE_CPU;
  o.cpu_threads = 1000000;
  CHECK(ag_policy_open(checkpoint, &o, &p) == AG_ERR_ARGUMENT, "too many threads");
  o.cpu_threads = 1;
  o.cpu_isa = "sse9";
  CHECK(ag_policy_open(checkpoint, &o, &p) == AG_ERR_ARGUMENT, "unknown instruction set");
  CHECK(strstr(ag_last_error(), "cpu_isa") != NULL, "message names cpu_isa");
  CHECK(ag_policy_open(NULL, &o, &p) == AG_ERR_ARGUMENT, "NULL path");

  /* The fixture, on the portable path and on the default one. */
  const char *isas[2] = {"portable", NULL};
  float *actions = calloc(k, sizeof(float));
  for (int i = 0; i < 2; i++) {
    o.cpu_isa = isas[i];
    p = NULL;
    CHECK(ag_policy_open(checkpoint, &o, &p) == AG_OK && p != NULL, "open (cpu_isa %s)",
          isas[i] ? isas[i] : "NULL");
    if (!p) continue;
    char name[512];
    ag_policy_device(p, name, sizeof name);
    CHECK(strncmp(name, "cpu (1 thread", 13) == 0, "device \"%s\"", name);
    ag_config c;
    CHECK(ag_policy_config(p, &c) == AG_OK && (size_t)c.chunk * c.joints == k, "config");
    CHECK(ag_policy_infer(p, frame, frame_len, proprio, proprio_len, latent, latent_len, actions,
                          k) == AG_OK,
          "infer");
    double err = 0, scale = 0;
    for (size_t j = 0; j < k; j++) {
      double d = fabs((double)actions[j] - (double)expected[j]);
      if (!(d <= err)) err = d;
      if (fabs(expected[j]) > scale) scale = fabs(expected[j]);
    }
    printf("0.2.0 host, cpu_isa %s: max|err|/max|want| = %.2e\n", isas[i] ? isas[i] : "NULL",
           err / scale);
    CHECK(err / scale <= 1e-4, "fixture error %.3e", err / scale);
    CHECK(ag_policy_close(p) == AG_OK, "close");
    CHECK(ag_policy_close(p) == AG_ERR_HANDLE, "double close");
  }
  char path[4096];
  snprintf(path, sizeof path, "%s/actions_0_2.bin", dir);
  FILE *f = fopen(path, "wb");
  CHECK(f && fwrite(actions, sizeof(float), k, f) == k && fclose(f) == 0, "write %s", path);

  /* The ensemble's entry points are unchanged. */
  ag_ensemble *e = NULL;
  float chunk[2] = {1.0f, 2.0f}, out[1];
  CHECK(ag_ensemble_new(0.01f, 2, 1, &e) == AG_OK, "ensemble");
  CHECK(ag_ensemble_push(e, 0, chunk, 2) == AG_OK, "push");
  CHECK(ag_ensemble_command(e, 1, out, 1) == AG_OK && out[0] == 2.0f, "command");
  CHECK(ag_ensemble_free(e) == AG_OK, "free");

  free(actions);
  free(frame);
  free(proprio);
  free(latent);
  free(expected);
  if (failures) {
    fprintf(stderr, "%d check(s) failed\n", failures);
    return 1;
  }
  printf("0.2.0 host: all checks passed (library autograsp %s)\n", ag_version());
  return 0;
}
