/*
 * autograsp.h: the C ABI of autograsp, an inference engine for the VTM-VAE
 * decoder that drives a prosthetic hand (shared/spec/MODEL.md).
 *
 * Link libautograsp.a (plus the system libraries the README lists) or
 * libautograsp.so. Every function that returns ag_status sets this thread's
 * last error message on failure (ag_last_error) and clears it on success.
 * A refused call leaves its handle as it was. The message is one line:
 * control characters from a path or a tensor key are escaped (\n, \x1b).
 * The library writes nothing to stdout or stderr.
 *
 * Handles are checked against a registry of live handles (their values are
 * never reused): a handle closed or freed already, or one the library never
 * returned, is AG_ERR_HANDLE, not undefined behaviour. One handle is used
 * by one thread at a time: a call on a handle while another thread's call
 * on it runs is AG_ERR_BUSY and does nothing (it never waits, and never
 * computes on a decoder another step is updating). Different handles may
 * be used from different threads at once.
 *
 * tests/capi.rs checks these declarations against the Rust ones
 * (engine/capi/src/lib.rs): names, types, values and order.
 */
#ifndef AUTOGRASP_H
#define AUTOGRASP_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef enum ag_status {
  AG_OK = 0,
  AG_ERR_ARGUMENT = 1,   /* null pointer, wrong length, bad option */
  AG_ERR_CHECKPOINT = 2, /* cannot read the file, or it fails validation */
  AG_ERR_DEVICE = 3,     /* no usable device for the requested choice */
  AG_ERR_INPUT = 4,      /* non-finite input values */
  AG_ERR_INFERENCE = 5,  /* the step failed: device lost, non-finite output */
  AG_ERR_INTERNAL = 6,   /* a bug (a caught panic); the handle must be closed */
  AG_ERR_EMPTY = 7,      /* the ensemble has no chunk yet */
  AG_ERR_HANDLE = 8,     /* not a live handle: closed/freed already, or not from this library */
  AG_ERR_BUSY = 9,       /* another thread is using this handle right now; nothing was done */
} ag_status;

typedef enum ag_device { AG_DEVICE_CPU = 0, AG_DEVICE_GPU = 1, AG_DEVICE_AUTO = 2 } ag_device;

/* The largest ag_options.cpu_threads; a larger value is AG_ERR_ARGUMENT. */
#define AG_MAX_CPU_THREADS 1024

typedef struct ag_options {
  ag_device device;     /* default AG_DEVICE_AUTO */
  const char *adapter;  /* substring of the GPU adapter's name, or NULL */
  uint32_t cpu_threads; /* 0 = all cores; at most AG_MAX_CPU_THREADS (1024) */
  bool force_f32;       /* widen F16 weights on the GPU */
  const char *cpu_isa;  /* CPU path's instruction set: "amx", "avx512", "avx2",
                           "portable", or NULL = the fastest this CPU has */
} ag_options;

typedef struct ag_config {
  uint32_t image_height, image_width, history, chunk, latent_dim, joints, forces;
} ag_config;

typedef struct ag_policy ag_policy;
typedef struct ag_ensemble ag_ensemble;

const char *ag_version(void);    /* static string, e.g. "0.2.0" */
const char *ag_last_error(void); /* this thread's last error message, "" if none */
void ag_options_default(ag_options *options);
/* options may be NULL (the defaults); on failure *out is NULL. */
ag_status ag_policy_open(const char *checkpoint_path, const ag_options *options, ag_policy **out);
ag_status ag_policy_config(const ag_policy *policy, ag_config *out);
size_t ag_policy_device(const ag_policy *policy, char *buf, size_t buf_len); /* like snprintf */
ag_status ag_policy_infer(ag_policy *policy,
                          const uint8_t *frame_rgb8, size_t frame_len, /* H*W*3, row-major RGB */
                          const float *proprio, size_t proprio_len,    /* history*(joints+forces), oldest first */
                          const float *latent, size_t latent_len,      /* latent_dim */
                          float *actions, size_t actions_len);         /* out: chunk*joints, degrees */
/* NULL is a no-op (AG_OK); closed already: AG_ERR_HANDLE; in use: AG_ERR_BUSY (stays open). */
ag_status ag_policy_close(ag_policy *policy);
/* m finite and >= 0; chunk and joints in 1..4096. */
ag_status ag_ensemble_new(float m, uint32_t chunk, uint32_t joints, ag_ensemble **out);
ag_status ag_ensemble_push(ag_ensemble *ensemble, uint64_t step, const float *chunk, size_t chunk_len);
/* steps in non-decreasing order; holds the newest chunk's last action when none covers step. */
ag_status ag_ensemble_command(ag_ensemble *ensemble, uint64_t step, float *out, size_t out_len);
/* NULL is a no-op (AG_OK); freed already: AG_ERR_HANDLE; in use: AG_ERR_BUSY (kept). */
ag_status ag_ensemble_free(ag_ensemble *ensemble);

#ifdef __cplusplus
}
#endif

#endif /* AUTOGRASP_H */
