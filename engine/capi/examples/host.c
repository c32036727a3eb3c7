/*
 * A minimal C host of libautograsp, built with pkg-config only:
 *
 *   cc host.c $(pkg-config --cflags --libs autograsp) -o host          (shared)
 *   cc host.c $(pkg-config --cflags --libs autograsp-static) -o host   (static)
 *   ./host CHECKPOINT [STEPS]
 *
 * It sets options for a small shared host (the CPU, 2 workers that yield
 * their cores between a step's parallel regions), loads the checkpoint,
 * then runs STEPS (default 5) steps of the control loop on a synthetic
 * frame: infer, push the chunk into the temporal ensemble, take the
 * command. It exits 0 when every call succeeds and every command is
 * finite; otherwise 1 with the library's message. engine/capi/check-install.sh
 * builds and runs it against an installed prefix.
 */
#include <autograsp.h>

#include <math.h>
#include <stdio.h>
#include <stdlib.h>

static int fail(const char *call) {
  fprintf(stderr, "%s: %s\n", call, ag_last_error());
  return 1;
}

int main(int argc, char **argv) {
  if (argc < 2 || argc > 3) {
    fprintf(stderr, "usage: %s CHECKPOINT [STEPS]\n", argv[0]);
    return 2;
  }
  int steps = argc == 3 ? atoi(argv[2]) : 5;
  printf("autograsp %s, ABI %u (header %u)\n", ag_version(), ag_abi_version(),
         (unsigned)AG_ABI_VERSION);

  ag_options *o = NULL;
  if (ag_options_new(&o) != AG_OK) return fail("ag_options_new");
  if (ag_options_set_device(o, AG_DEVICE_CPU) != AG_OK) return fail("ag_options_set_device");
  if (ag_options_set_cpu_threads(o, 2) != AG_OK) return fail("ag_options_set_cpu_threads");
  if (ag_options_set_cpu_yield(o, true) != AG_OK) return fail("ag_options_set_cpu_yield");
  ag_policy *p = NULL;
  ag_status s = ag_policy_load(AG_ABI_VERSION, argv[1], o, &p);
  ag_options_free(o); /* the policy keeps its own copy */
  if (s != AG_OK) return fail("ag_policy_load");

  ag_config c;
  if (ag_policy_config(p, &c) != AG_OK) return fail("ag_policy_config");
  char device[256];
  ag_policy_device(p, device, sizeof device);
  printf("model %ux%u, chunk %u, %u joints, on %s\n", c.image_width, c.image_height, c.chunk,
         c.joints, device);
  size_t frame_len = (size_t)c.image_height * c.image_width * 3;
  size_t proprio_len = (size_t)c.history * (c.joints + c.forces);
  size_t chunk_len = (size_t)c.chunk * c.joints;
  uint8_t *frame = malloc(frame_len);
  float *proprio = calloc(proprio_len, sizeof(float));
  float *latent = calloc(c.latent_dim, sizeof(float));
  float *actions = malloc(chunk_len * sizeof(float));
  float *command = malloc(c.joints * sizeof(float));
  ag_ensemble *e = NULL;
  int status = 1;
  if (!frame || !proprio || !latent || !actions || !command) {
    fprintf(stderr, "out of memory\n");
    goto done;
  }
  if (ag_ensemble_new(0.01f, c.chunk, c.joints, &e) != AG_OK) {
    fail("ag_ensemble_new");
    goto done;
  }
  for (int step = 0; step < steps; step++) {
    for (size_t i = 0; i < frame_len; i++) frame[i] = (uint8_t)((i * 7 + (size_t)step) & 0xff);
    if (ag_policy_infer(p, frame, frame_len, proprio, proprio_len, latent, c.latent_dim, actions,
                        chunk_len) != AG_OK) {
      fail("ag_policy_infer");
      goto done;
    }
    if (ag_ensemble_push(e, (uint64_t)step, actions, chunk_len) != AG_OK ||
        ag_ensemble_command(e, (uint64_t)step, command, c.joints) != AG_OK) {
      fail("ag_ensemble");
      goto done;
    }
    for (uint32_t j = 0; j < c.joints; j++) {
      if (!isfinite(command[j])) {
        fprintf(stderr, "step %d: joint %u is not finite\n", step, j);
        goto done;
      }
    }
  }
  printf("%d steps; last command, joint 0: %.4f degrees\n", steps, command[0]);
  status = 0;
done:
  ag_ensemble_free(e);
  ag_policy_close(p);
  free(frame);
  free(proprio);
  free(latent);
  free(actions);
  free(command);
  return status;
}
