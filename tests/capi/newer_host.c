/*
 * A host built against a header newer than the library it runs with:
 * tests/capi.rs compiles it against a copy of autograsp.h whose
 * AG_ABI_VERSION is one more than the library's, as the next ABI version's
 * header would declare. Every entry point it calls exists in this
 * library; ag_policy_load must refuse it with AG_ERR_VERSION and a message
 * that says what to do, and hand out no policy.
 *
 * Usage: newer_host CHECKPOINT. Exit 0 when refused as expected.
 */
#include "autograsp.h"

#include <stdio.h>
#include <string.h>

int main(int argc, char **argv) {
  if (argc != 2) {
    fprintf(stderr, "usage: %s CHECKPOINT\n", argv[0]);
    return 2;
  }
  if (ag_abi_version() >= AG_ABI_VERSION) {
    fprintf(stderr, "built against ABI %u, library ABI %u: not a newer header\n",
            (unsigned)AG_ABI_VERSION, ag_abi_version());
    return 1;
  }
  ag_options *o = NULL;
  if (ag_options_new(&o) != AG_OK || ag_options_set_device(o, AG_DEVICE_CPU) != AG_OK) {
    fprintf(stderr, "options: %s\n", ag_last_error());
    return 1;
  }
  ag_policy *p = (ag_policy *)&o;
  ag_status s = ag_policy_load(AG_ABI_VERSION, argv[1], o, &p);
  printf("ag_policy_load: status %d: %s\n", (int)s, ag_last_error());
  int remedy = strstr(ag_last_error(), "link the library") != NULL;
  ag_options_free(o);
  if (s != AG_ERR_VERSION || p != NULL || !remedy) {
    fprintf(stderr, "expected AG_ERR_VERSION, no handle and the remedy\n");
    if (p != NULL && s == AG_OK) ag_policy_close(p);
    return 1;
  }
  printf("refused as expected\n");
  return 0;
}
