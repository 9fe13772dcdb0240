/* What the C examples share: the check that the header and the library speak the same C
 * ABI version, and the rotation error of a pose against its ground truth. Header-only, so
 * that each example still builds with one cc command. */
#ifndef SRCLOC_EXAMPLES_COMMON_H
#define SRCLOC_EXAMPLES_COMMON_H

#include <math.h>
#include <stdio.h>

#include "srcloc.h"

/* 1 when the library is the C ABI version this header declares, else 0 with a message. */
static inline int abi_version_matches(void) {
    if (srcloc_capi_version() == SRCLOC_CAPI_VERSION) return 1;
    fprintf(stderr, "header is C ABI version %d, library %u\n", SRCLOC_CAPI_VERSION,
            srcloc_capi_version());
    return 0;
}

/* Angle in degrees of R_a^T R_b, the rotations of two row-major 4 x 4 poses. */
static inline double rotation_error_deg(const double a[16], const double b[16]) {
    double trace = 0.0;
    for (int i = 0; i < 3; i++) {
        for (int k = 0; k < 3; k++) trace += a[k * 4 + i] * b[k * 4 + i];
    }
    double cosine = (trace - 1.0) / 2.0;
    cosine = cosine > 1.0 ? 1.0 : (cosine < -1.0 ? -1.0 : cosine);
    return acos(cosine) * 180.0 / acos(-1.0);
}

#endif
