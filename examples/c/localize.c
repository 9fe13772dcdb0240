/* Localizes one synthetic query through srcloc's C ABI and checks it against ground truth.
 *
 *   cargo run --release -p srcloc_capi --example write_problem -- problem.bin
 *   cc -std=c99 -Wall -Wextra -I crates/srcloc_capi/include examples/c/localize.c \
 *      "$TARGET_DIR/release/libsrcloc_capi.a" -lpthread -ldl -lm -o localize
 *   ./localize problem.bin
 *
 * The problem file (written by write_problem.rs), little-endian: "SRCLPRB1", u64 N, u64 q,
 * f64 K[9], f64 true cam_from_world[16] (both row-major), f64 pixels[2N], f64 cands[3Nq].
 * Exit status 0 when the pose is within 5 cm / 1.5 degrees of the truth and the bad-input
 * call returns its documented error code. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common.h"
#include "srcloc.h"

#define MAX_CENTRE_ERROR_M 0.05
#define MAX_ROTATION_ERROR_DEG 1.5

static int read_exact(FILE *f, void *out, size_t bytes, const char *what) {
    if (fread(out, 1, bytes, f) != bytes) {
        fprintf(stderr, "problem file: truncated while reading %s\n", what);
        return 0;
    }
    return 1;
}

/* Camera centre -R^T t of a row-major world-to-camera pose. */
static void centre_of(const double m[16], double c[3]) {
    for (int i = 0; i < 3; i++) {
        c[i] = -(m[0 * 4 + i] * m[3] + m[1 * 4 + i] * m[7] + m[2 * 4 + i] * m[11]);
    }
}

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: %s PROBLEM_FILE\n", argv[0]);
        return 2;
    }
    if (!abi_version_matches()) return 1;

    FILE *f = fopen(argv[1], "rb");
    if (!f) {
        perror(argv[1]);
        return 2;
    }
    char magic[8];
    uint64_t n = 0, q = 0;
    double k_33[9], truth[16];
    int ok = read_exact(f, magic, 8, "the magic") && memcmp(magic, "SRCLPRB1", 8) == 0 &&
             read_exact(f, &n, 8, "N") && read_exact(f, &q, 8, "q") && n > 0 && q > 0 &&
             n < (1u << 24) && q <= 64 && read_exact(f, k_33, sizeof k_33, "K") &&
             read_exact(f, truth, sizeof truth, "the true pose");
    size_t pixels_len = 2 * (size_t)n, candidates_len = 3 * (size_t)n * (size_t)q;
    double *pixels = ok ? malloc(pixels_len * sizeof(double)) : NULL;
    double *candidates = ok ? malloc(candidates_len * sizeof(double)) : NULL;
    ok = ok && pixels && candidates &&
         read_exact(f, pixels, pixels_len * sizeof(double), "the pixels") &&
         read_exact(f, candidates, candidates_len * sizeof(double), "the candidates");
    fclose(f);
    if (!ok) {
        fprintf(stderr, "%s: not a srcloc problem file (or out of memory)\n", argv[1]);
        free(pixels);
        free(candidates);
        return 2;
    }

    SrclocRansacOptions options;
    srcloc_ransac_options_default(&options);
    options.seed = 0;

    int failures = 0;
    SrclocEstimate *estimate = NULL;
    SrclocStatus status = srcloc_ransac(pixels, pixels_len, candidates, candidates_len, q, k_33,
                                        &options, &estimate);
    if (status != SRCLOC_OK) {
        fprintf(stderr, "srcloc_ransac: %s: %s\n", srcloc_status_name(status),
                srcloc_last_error_message());
        failures++;
    } else {
        SrclocEstimateSummary s;
        srcloc_estimate_summary(estimate, &s);
        double c_found[3], c_true[3];
        centre_of(s.cam_from_world, c_found);
        centre_of(truth, c_true);
        double dc = sqrt(pow(c_found[0] - c_true[0], 2) + pow(c_found[1] - c_true[1], 2) +
                         pow(c_found[2] - c_true[2], 2));
        double dr = rotation_error_deg(s.cam_from_world, truth);
        unsigned char *inliers = malloc(s.n_rows);
        size_t counted = 0;
        if (inliers && srcloc_estimate_inliers(estimate, inliers, s.n_rows) == SRCLOC_OK) {
            for (size_t i = 0; i < s.n_rows; i++) counted += inliers[i];
        }
        free(inliers);
        printf("pose found=%d: %.2f cm, %.3f deg from the truth; %zu/%zu inliers; %zu "
               "hypotheses; %.1f ms\n",
               s.found, dc * 100.0, dr, s.n_inliers, s.n_rows, s.hypotheses_scored, s.time_ms);
        SrclocStageTimes t;
        if (srcloc_estimate_stage_times(estimate, &t) == SRCLOC_OK) {
            printf("  of which sampling %.1f, scoring %.1f, polishing %.1f, refinement %.1f ms\n",
                   t.sample_ms, t.score_ms, t.polish_ms, t.refine_ms);
        }
        if (!s.found || !(dc < MAX_CENTRE_ERROR_M) || !(dr < MAX_ROTATION_ERROR_DEG)) {
            fprintf(stderr, "FAIL: pose outside %.0f cm / %.1f deg\n", MAX_CENTRE_ERROR_M * 100,
                    MAX_ROTATION_ERROR_DEG);
            failures++;
        }
        if (counted != s.n_inliers) {
            fprintf(stderr, "FAIL: inlier mask has %zu, summary %zu\n", counted, s.n_inliers);
            failures++;
        }
    }
    srcloc_estimate_free(estimate);

    /* Bad input: a candidate table one value short, then a null pixel pointer. Both must
     * return their documented codes with a message naming the argument, and no handle. */
    SrclocEstimate *none = NULL;
    status = srcloc_ransac(pixels, pixels_len, candidates, candidates_len - 1, q, k_33, NULL,
                           &none);
    printf("wrong length -> %s: %s\n", srcloc_status_name(status), srcloc_last_error_message());
    if (status != SRCLOC_ERR_INVALID_INPUT || none != NULL ||
        strncmp(srcloc_last_error_message(), "candidates_len:", 15) != 0) {
        fprintf(stderr, "FAIL: expected SRCLOC_ERR_INVALID_INPUT naming candidates_len\n");
        failures++;
    }
    status = srcloc_ransac(NULL, pixels_len, candidates, candidates_len, q, k_33, NULL, &none);
    printf("null pixels  -> %s: %s\n", srcloc_status_name(status), srcloc_last_error_message());
    if (status != SRCLOC_ERR_NULL_POINTER || none != NULL) {
        fprintf(stderr, "FAIL: expected SRCLOC_ERR_NULL_POINTER\n");
        failures++;
    }

    free(pixels);
    free(candidates);
    if (failures == 0) printf("OK\n");
    return failures == 0 ? 0 : 1;
}
