/* Localizes real query images with an export of `srcloc export` through srcloc's C ABI
 * (no Python in this process) and checks every pose against its ground truth.
 *
 *   localize_images EXPORT_DIR QUERY_DIR NAME...
 *
 * For each NAME, QUERY_DIR holds NAME.ppm (binary 8-bit RGB), NAME.K.txt (K's 9 values,
 * row-major) and NAME.cam_to_world.txt (the true camera-to-world pose, 16 values,
 * row-major), as srcloc.export.write_query_files writes them. Each query after the first is
 * also tracked (srcloc_localizer_track) from the pose found for the one before it, as a
 * video's frame would be. Exit status 0 when every query is found and localized within
 * 2 cm / 1 degree of its ground truth and tracked within 5 cm / 1 degree (the tracked step
 * fits the fine map alone, from a prior a frame behind: its poses lie ~0.6 cm from the
 * localized ones on SUN3D, whose own poses are good to 1-2 cm), without the classifier, and
 * opening a folder that is not an export returns SRCLOC_ERR_BAD_FILE with a one-line
 * message. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "common.h"
#include "srcloc.h"

#define MAX_CENTRE_ERROR_M 0.02
#define MAX_ROTATION_ERROR_DEG 1.0
#define MAX_TRACKED_CENTRE_ERROR_M 0.05

/* The n doubles of a whitespace-separated text file. */
static int read_doubles(const char *path, double *out, int n) {
    FILE *f = fopen(path, "r");
    if (!f) {
        perror(path);
        return 0;
    }
    int ok = 1;
    for (int i = 0; i < n && ok; i++) ok = fscanf(f, "%lf", &out[i]) == 1;
    fclose(f);
    if (!ok) fprintf(stderr, "%s: expected %d numbers\n", path, n);
    return ok;
}

/* A binary PPM (P6, maxval 255); the caller frees the pixels. */
static uint8_t *read_ppm(const char *path, size_t *height, size_t *width) {
    FILE *f = fopen(path, "rb");
    if (!f) {
        perror(path);
        return NULL;
    }
    int maxval = 0;
    uint8_t *pixels = NULL;
    if (fscanf(f, "P6 %zu %zu %d", width, height, &maxval) == 3 && maxval == 255 &&
        fgetc(f) != EOF && *width > 0 && *height > 0 && *width < 65536 && *height < 65536) {
        size_t bytes = *width * *height * 3;
        pixels = malloc(bytes);
        if (pixels && fread(pixels, 1, bytes, f) != bytes) {
            free(pixels);
            pixels = NULL;
        }
    }
    fclose(f);
    if (!pixels) fprintf(stderr, "%s: not a readable 8-bit binary PPM\n", path);
    return pixels;
}

int main(int argc, char **argv) {
    if (argc < 4) {
        fprintf(stderr, "usage: %s EXPORT_DIR QUERY_DIR NAME...\n", argv[0]);
        return 2;
    }
    if (!abi_version_matches()) return 1;
    int failures = 0;

    /* A folder that is not an export: the documented code, one line, no handle. */
    SrclocLocalizer *none = NULL;
    SrclocStatus status = srcloc_localizer_open(argv[2], NULL, &none);
    printf("open %s -> %s: %s\n", argv[2], srcloc_status_name(status),
           srcloc_last_error_message());
    if (status != SRCLOC_ERR_BAD_FILE || none != NULL ||
        strchr(srcloc_last_error_message(), '\n') != NULL) {
        fprintf(stderr, "FAIL: expected SRCLOC_ERR_BAD_FILE in one line and no handle\n");
        failures++;
    }

    SrclocLocalizerOptions open_options;
    srcloc_localizer_options_default(&open_options);
    open_options.num_threads = 2;
    SrclocLocalizer *localizer = NULL;
    status = srcloc_localizer_open(argv[1], &open_options, &localizer);
    if (status != SRCLOC_OK) {
        fprintf(stderr, "srcloc_localizer_open: %s: %s\n", srcloc_status_name(status),
                srcloc_last_error_message());
        return 1;
    }
    SrclocLocalizeOptions options;
    srcloc_localize_options_default(&options);
    options.num_threads = 2;

    char path[4096];
    double previous[16];
    int have_previous = 0;
    for (int q = 3; q < argc; q++) {
        const char *name = argv[q];
        double k_33[9], truth[16];
        size_t height = 0, width = 0;
        snprintf(path, sizeof path, "%s/%s.K.txt", argv[2], name);
        int ok = read_doubles(path, k_33, 9);
        snprintf(path, sizeof path, "%s/%s.cam_to_world.txt", argv[2], name);
        ok = ok && read_doubles(path, truth, 16);
        snprintf(path, sizeof path, "%s/%s.ppm", argv[2], name);
        uint8_t *pixels = ok ? read_ppm(path, &height, &width) : NULL;
        if (!pixels) {
            failures++;
            continue;
        }
        SrclocLocalization found, tracked;
        status = srcloc_localizer_localize(localizer, pixels, height * width * 3, height, width,
                                           k_33, &options, &found);
        SrclocStatus track_status = SRCLOC_OK;
        if (status == SRCLOC_OK && have_previous)
            track_status = srcloc_localizer_track(localizer, pixels, height * width * 3, height,
                                                  width, k_33, previous, &options, &tracked);
        free(pixels);
        if (status != SRCLOC_OK || track_status != SRCLOC_OK) {
            fprintf(stderr, "%s: %s: %s\n", name,
                    srcloc_status_name(status != SRCLOC_OK ? status : track_status),
                    srcloc_last_error_message());
            failures++;
            continue;
        }
        if (have_previous) {
            double tc = 0.0;
            for (int i = 0; i < 3; i++)
                tc += pow(tracked.cam_to_world[i * 4 + 3] - truth[i * 4 + 3], 2);
            tc = sqrt(tc);
            double tr = rotation_error_deg(tracked.cam_to_world, truth);
            printf("%s tracked: found=%d %.2f cm %.3f deg from the truth, confidence %.3f; "
                   "classifier %.0f, total %.0f ms\n",
                   name, tracked.found, tc * 100.0, tr, tracked.confidence,
                   tracked.classifier_ms, tracked.total_ms);
            if (!tracked.found || !(tc < MAX_TRACKED_CENTRE_ERROR_M) ||
                !(tr < MAX_ROTATION_ERROR_DEG) || tracked.classifier_ms != 0.0) {
                fprintf(stderr, "FAIL: %s tracked outside %.0f cm / %.0f deg or classified\n",
                        name, MAX_TRACKED_CENTRE_ERROR_M * 100, MAX_ROTATION_ERROR_DEG);
                failures++;
            }
        }
        memcpy(previous, found.cam_to_world, sizeof previous);
        have_previous = found.found;
        double dc = 0.0;
        for (int i = 0; i < 3; i++) dc += pow(found.cam_to_world[i * 4 + 3] - truth[i * 4 + 3], 2);
        dc = sqrt(dc);
        double dr = rotation_error_deg(found.cam_to_world, truth);
        printf("%s: found=%d %.2f cm %.3f deg from the truth, confidence %.3f, %zu inliers; "
               "extractor %.0f, classifier %.0f, ransac %.0f, match %.0f, total %.0f ms\n",
               name, found.found, dc * 100.0, dr, found.confidence, found.n_inliers,
               found.extractor_ms, found.classifier_ms, found.ransac_ms, found.match_ms,
               found.total_ms);
        printf("  cam_to_world");
        for (int i = 0; i < 12; i++) printf(" %.6f", found.cam_to_world[i]);
        printf("\n");
        if (!found.found || !(dc < MAX_CENTRE_ERROR_M) || !(dr < MAX_ROTATION_ERROR_DEG)) {
            fprintf(stderr, "FAIL: %s outside %.0f cm / %.0f deg\n", name,
                    MAX_CENTRE_ERROR_M * 100, MAX_ROTATION_ERROR_DEG);
            failures++;
        }
    }

    /* A wrong image length: the documented code naming the argument. */
    uint8_t small[32 * 32 * 3] = {0};
    double k_33[9] = {500, 0, 16, 0, 500, 16, 0, 0, 1};
    SrclocLocalization unused;
    status = srcloc_localizer_localize(localizer, small, sizeof small - 1, 32, 32, k_33, NULL,
                                       &unused);
    printf("wrong length -> %s: %s\n", srcloc_status_name(status), srcloc_last_error_message());
    if (status != SRCLOC_ERR_INVALID_INPUT ||
        strncmp(srcloc_last_error_message(), "image:", 6) != 0) {
        fprintf(stderr, "FAIL: expected SRCLOC_ERR_INVALID_INPUT naming image\n");
        failures++;
    }
    srcloc_localizer_free(localizer);
    if (failures == 0) printf("OK\n");
    return failures == 0 ? 0 : 1;
}
