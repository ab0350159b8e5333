/* Native Embree ray-casting harness for benches/raycast_compare.py.
 *
 * Usage: embree_native VERTICES.npy FACES.npy RAYS.npy THREADS REPEAT OUT_T.npy [MODE [FLAGS]]
 *   VERTICES.npy  <f4 [V,3]   FACES.npy <i4 [F,3]   RAYS.npy <f4 [N,6] (origin, direction)
 *   MODE          single (rtcIntersect1 per ray, the default), packet4 / packet8 / packet16
 *                 (rtcIntersect4/8/16 on packets of consecutive rays), packet (the widest packet
 *                 the device reports as native), stream (rtcIntersect1M on 256 consecutive rays,
 *                 coherent context flag).
 *   FLAGS         none (the default) or robust (RTC_SCENE_FLAG_ROBUST: Embree's watertight
 *                 Pluecker triangle test and conservative box test, the guarantees ours gives; on
 *                 this Skylake Xeon, Embree 3.13.5 then traces with BVH4Triangle4vIntersector1Pluecker
 *                 instead of BVH4Triangle4Intersector1Moeller, as its verbose=2 output shows).
 * Builds one static triangle scene (RTC_BUILD_QUALITY_MEDIUM, scene flags as FLAGS) on a device made with "threads=THREADS", traces every ray closest-hit
 * with tnear = 0, tfar = inf over THREADS pthreads (chunks of 1024 consecutive rays taken from an
 * atomic counter), keeps the fastest of REPEAT passes, writes t (f32 [N], inf on a miss) to
 * OUT_T.npy and prints one JSON line.
 *
 * Debian bookworm's libembree-dev is Embree 3.13.5: cc -O3 -march=native embree_native.c
 *   -lembree3 -lpthread
 */
#define _GNU_SOURCE
#include <embree3/rtcore.h>

#include <math.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define CHUNK 1024
#define STREAM_M 256

static void die(const char *fmt, const char *arg) {
    fprintf(stderr, "embree_native: ");
    fprintf(stderr, fmt, arg);
    fputc('\n', stderr);
    exit(1);
}

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

/* A tiny .npy reader: version 1/2/3 headers, little-endian '<f4' or '<i4', C order, 2-D. */
static void *read_npy(const char *path, const char *descr, size_t *rows, size_t *cols) {
    FILE *f = fopen(path, "rb");
    if (!f) die("cannot open %s", path);
    unsigned char magic[8];
    if (fread(magic, 1, 8, f) != 8 || memcmp(magic, "\x93NUMPY", 6) != 0) die("%s: not a .npy file", path);
    size_t hlen;
    if (magic[6] == 1) {
        unsigned char b[2];
        if (fread(b, 1, 2, f) != 2) die("%s: truncated header", path);
        hlen = b[0] | (size_t)b[1] << 8;
    } else {
        unsigned char b[4];
        if (fread(b, 1, 4, f) != 4) die("%s: truncated header", path);
        hlen = b[0] | (size_t)b[1] << 8 | (size_t)b[2] << 16 | (size_t)b[3] << 24;
    }
    char *h = calloc(hlen + 1, 1);
    if (fread(h, 1, hlen, f) != hlen) die("%s: truncated header", path);
    char want[32];
    snprintf(want, sizeof want, "'%s'", descr);
    if (!strstr(h, want)) die("%s: unexpected dtype (want little-endian %s)", path);
    if (strstr(h, "True")) die("%s: Fortran order is not supported", path);
    const char *s = strstr(h, "'shape'");
    if (!s || !(s = strchr(s, '('))) die("%s: no shape", path);
    char *end;
    *rows = strtoull(s + 1, &end, 10);
    while (*end == ',' || *end == ' ') end++;
    *cols = (*end == ')') ? 1 : strtoull(end, &end, 10);
    while (*end == ',' || *end == ' ') end++;
    if (*end != ')') die("%s: only 1-D and 2-D arrays are supported", path);
    free(h);
    size_t n = *rows * *cols;
    void *data = malloc(n * 4 + 16);
    if (fread(data, 4, n, f) != n) die("%s: truncated data", path);
    fclose(f);
    return data;
}

static void write_npy_f32(const char *path, const float *data, size_t n) {
    FILE *f = fopen(path, "wb");
    if (!f) die("cannot create %s", path);
    char h[128];
    int len = snprintf(h, sizeof h, "{'descr': '<f4', 'fortran_order': False, 'shape': (%zu,), }", n);
    int total = 10 + len + 1;
    int pad = (64 - total % 64) % 64;
    unsigned short hl = (unsigned short)(len + pad + 1);
    fwrite("\x93NUMPY\x01\x00", 1, 8, f);
    fputc(hl & 0xff, f);
    fputc(hl >> 8, f);
    fwrite(h, 1, len, f);
    for (int i = 0; i < pad; i++) fputc(' ', f);
    fputc('\n', f);
    if (fwrite(data, 4, n, f) != n) die("cannot write %s", path);
    fclose(f);
}

enum mode { SINGLE, PACKET4, PACKET8, PACKET16, STREAM };
static const char *mode_names[] = {"single", "packet4", "packet8", "packet16", "stream"};

struct job {
    RTCScene scene;
    const float *rays;
    float *t;
    size_t n;
    enum mode mode;
    atomic_size_t next;
};

static void trace_single(struct job *j, size_t a, size_t b) {
    struct RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    struct RTCRayHit rh;
    for (size_t i = a; i < b; i++) {
        const float *r = j->rays + 6 * i;
        rh.ray.org_x = r[0], rh.ray.org_y = r[1], rh.ray.org_z = r[2];
        rh.ray.dir_x = r[3], rh.ray.dir_y = r[4], rh.ray.dir_z = r[5];
        rh.ray.tnear = 0.0f, rh.ray.tfar = INFINITY;
        rh.ray.time = 0.0f, rh.ray.mask = 0xffffffffu, rh.ray.id = 0, rh.ray.flags = 0;
        rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
        rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
        rtcIntersect1(j->scene, &ctx, &rh);
        j->t[i] = rh.hit.geomID != RTC_INVALID_GEOMETRY_ID ? rh.ray.tfar : INFINITY;
    }
}

/* One packet routine per width: the RTCRayHitN structs differ only in their lane count. */
#define TRACE_PACKET(W)                                                                        \
    static void trace_packet##W(struct job *j, size_t a, size_t b) {                           \
        struct RTCIntersectContext ctx;                                                        \
        rtcInitIntersectContext(&ctx);                                                         \
        ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;                                       \
        RTC_ALIGN(64) struct RTCRayHit##W rh;                                                  \
        RTC_ALIGN(64) int valid[W];                                                            \
        for (size_t s = a; s < b; s += W) {                                                    \
            size_t m = b - s < W ? b - s : W;                                                  \
            for (size_t k = 0; k < W; k++) {                                                   \
                size_t i = s + (k < m ? k : 0);                                                \
                const float *r = j->rays + 6 * i;                                              \
                valid[k] = k < m ? -1 : 0;                                                     \
                rh.ray.org_x[k] = r[0], rh.ray.org_y[k] = r[1], rh.ray.org_z[k] = r[2];        \
                rh.ray.dir_x[k] = r[3], rh.ray.dir_y[k] = r[4], rh.ray.dir_z[k] = r[5];        \
                rh.ray.tnear[k] = 0.0f, rh.ray.tfar[k] = INFINITY, rh.ray.time[k] = 0.0f;      \
                rh.ray.mask[k] = 0xffffffffu, rh.ray.id[k] = 0, rh.ray.flags[k] = 0;           \
                rh.hit.geomID[k] = RTC_INVALID_GEOMETRY_ID;                                    \
                rh.hit.instID[0][k] = RTC_INVALID_GEOMETRY_ID;                                 \
            }                                                                                  \
            rtcIntersect##W(valid, j->scene, &ctx, &rh);                                       \
            for (size_t k = 0; k < m; k++)                                                     \
                j->t[s + k] = rh.hit.geomID[k] != RTC_INVALID_GEOMETRY_ID ? rh.ray.tfar[k]     \
                                                                          : INFINITY;          \
        }                                                                                      \
    }
TRACE_PACKET(4)
TRACE_PACKET(8)
TRACE_PACKET(16)

static void trace_stream(struct job *j, size_t a, size_t b) {
    struct RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
    static _Thread_local RTC_ALIGN(64) struct RTCRayHit rh[STREAM_M];
    for (size_t s = a; s < b; s += STREAM_M) {
        size_t m = b - s < STREAM_M ? b - s : STREAM_M;
        for (size_t k = 0; k < m; k++) {
            const float *r = j->rays + 6 * (s + k);
            struct RTCRayHit *q = &rh[k];
            q->ray.org_x = r[0], q->ray.org_y = r[1], q->ray.org_z = r[2];
            q->ray.dir_x = r[3], q->ray.dir_y = r[4], q->ray.dir_z = r[5];
            q->ray.tnear = 0.0f, q->ray.tfar = INFINITY;
            q->ray.time = 0.0f, q->ray.mask = 0xffffffffu, q->ray.id = 0, q->ray.flags = 0;
            q->hit.geomID = RTC_INVALID_GEOMETRY_ID;
            q->hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
        }
        rtcIntersect1M(j->scene, &ctx, rh, (unsigned)m, sizeof(struct RTCRayHit));
        for (size_t k = 0; k < m; k++)
            j->t[s + k] = rh[k].hit.geomID != RTC_INVALID_GEOMETRY_ID ? rh[k].ray.tfar : INFINITY;
    }
}

static void *worker(void *arg) {
    struct job *j = arg;
    for (;;) {
        size_t a = atomic_fetch_add(&j->next, CHUNK);
        if (a >= j->n) break;
        size_t b = a + CHUNK < j->n ? a + CHUNK : j->n;
        switch (j->mode) {
        case SINGLE: trace_single(j, a, b); break;
        case PACKET4: trace_packet4(j, a, b); break;
        case PACKET8: trace_packet8(j, a, b); break;
        case PACKET16: trace_packet16(j, a, b); break;
        case STREAM: trace_stream(j, a, b); break;
        }
    }
    return NULL;
}

static void on_error(void *user, enum RTCError code, const char *msg) {
    (void)user;
    fprintf(stderr, "embree_native: Embree error %d: %s\n", (int)code, msg ? msg : "");
    exit(1);
}

int main(int argc, char **argv) {
    if (argc < 7 || argc > 9) {
        fprintf(stderr,
                "usage: %s VERTICES.npy FACES.npy RAYS.npy THREADS REPEAT OUT_T.npy "
                "[single|packet|packet4|packet8|packet16|stream [none|robust]]\n",
                argv[0]);
        return 2;
    }
    int threads = atoi(argv[4]), repeat = atoi(argv[5]);
    if (threads < 1) threads = 1;
    if (repeat < 1) repeat = 1;
    const char *mode_arg = argc >= 8 ? argv[7] : "single";
    const char *flags_arg = argc >= 9 ? argv[8] : "none";
    int robust = 0;
    if (!strcmp(flags_arg, "robust")) robust = 1;
    else if (strcmp(flags_arg, "none")) die("unknown scene flags %s (none or robust)", flags_arg);

    size_t nv, cv, nf, cf, nr, cr;
    float *verts = read_npy(argv[1], "<f4", &nv, &cv);
    int32_t *faces = read_npy(argv[2], "<i4", &nf, &cf);
    float *rays = read_npy(argv[3], "<f4", &nr, &cr);
    if (cv != 3 || cf != 3 || cr != 6) die("%s", "expected vertices [V,3], faces [F,3], rays [N,6]");
    for (size_t i = 0; i < 3 * nf; i++)
        if (faces[i] < 0 || (size_t)faces[i] >= nv) die("%s", "face index out of range");

    /* EMBREE_NATIVE_CONFIG adds to the device configuration, e.g. "isa=avx2" for a run under
       valgrind, which has no AVX-512 (benches/raycast_instructions.py). */
    const char *extra = getenv("EMBREE_NATIVE_CONFIG");
    char config[256];
    snprintf(config, sizeof config, "threads=%d%s%s", threads, extra && *extra ? "," : "", extra ? extra : "");
    RTCDevice device = rtcNewDevice(config);
    if (!device) die("rtcNewDevice(%s) failed", config);
    rtcSetDeviceErrorFunction(device, on_error, NULL);

    enum mode mode;
    if (!strcmp(mode_arg, "single")) mode = SINGLE;
    else if (!strcmp(mode_arg, "packet4")) mode = PACKET4;
    else if (!strcmp(mode_arg, "packet8")) mode = PACKET8;
    else if (!strcmp(mode_arg, "packet16")) mode = PACKET16;
    else if (!strcmp(mode_arg, "stream")) mode = STREAM;
    else if (!strcmp(mode_arg, "packet")) {
        mode = rtcGetDeviceProperty(device, RTC_DEVICE_PROPERTY_NATIVE_RAY16_SUPPORTED)  ? PACKET16
               : rtcGetDeviceProperty(device, RTC_DEVICE_PROPERTY_NATIVE_RAY8_SUPPORTED) ? PACKET8
                                                                                         : PACKET4;
    } else die("unknown mode %s", mode_arg);

    RTCScene scene = rtcNewScene(device);
    rtcSetSceneBuildQuality(scene, RTC_BUILD_QUALITY_MEDIUM);
    if (robust) rtcSetSceneFlags(scene, RTC_SCENE_FLAG_ROBUST);
    RTCGeometry geom = rtcNewGeometry(device, RTC_GEOMETRY_TYPE_TRIANGLE);
    rtcSetGeometryBuildQuality(geom, RTC_BUILD_QUALITY_MEDIUM);
    /* Copies into Embree-owned buffers (Embree pads them as its SIMD loads need). */
    float *vb = rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 12, nv);
    memcpy(vb, verts, nv * 12);
    unsigned *ib = rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 12, nf);
    memcpy(ib, faces, nf * 12);
    rtcCommitGeometry(geom);
    rtcAttachGeometry(scene, geom);
    rtcReleaseGeometry(geom);
    double t0 = now();
    rtcCommitScene(scene);
    double build_s = now() - t0;

    float *t = malloc(nr * sizeof(float));
    pthread_t *tid = malloc(threads * sizeof(pthread_t));
    double best = INFINITY;
    for (int p = 0; p < repeat; p++) {
        struct job j = {.scene = scene, .rays = rays, .t = t, .n = nr, .mode = mode};
        atomic_init(&j.next, 0);
        double s = now();
        for (int i = 0; i < threads; i++)
            if (pthread_create(&tid[i], NULL, worker, &j)) die("%s", "pthread_create failed");
        for (int i = 0; i < threads; i++) pthread_join(tid[i], NULL);
        double e = now() - s;
        if (e < best) best = e;
    }
    size_t hits = 0;
    for (size_t i = 0; i < nr; i++) hits += isfinite(t[i]) != 0;
    write_npy_f32(argv[6], t, nr);

    printf("{\"rays\": %zu, \"hits\": %zu, \"triangles\": %zu, \"build_s\": %.6f, \"trace_s\": %.6f, "
           "\"rays_per_s\": %.1f, \"threads\": %d, \"mode\": \"%s\", \"build_quality\": \"medium\", "
           "\"scene_flags\": \"%s\", \"native_ray4\": %d, \"native_ray8\": %d, \"native_ray16\": %d, "
           "\"native_stream\": %d, \"embree_version\": \"%d.%d.%d\", \"embree_header\": \"%s\", "
           "\"repeat\": %d}\n",
           nr, hits, nf, build_s, best, nr / (best > 1e-12 ? best : 1e-12), threads, mode_names[mode],
           robust ? "robust" : "none", (int)rtcGetDeviceProperty(device, RTC_DEVICE_PROPERTY_NATIVE_RAY4_SUPPORTED),
           (int)rtcGetDeviceProperty(device, RTC_DEVICE_PROPERTY_NATIVE_RAY8_SUPPORTED),
           (int)rtcGetDeviceProperty(device, RTC_DEVICE_PROPERTY_NATIVE_RAY16_SUPPORTED),
           (int)rtcGetDeviceProperty(device, RTC_DEVICE_PROPERTY_RAY_STREAM_SUPPORTED),
           (int)rtcGetDeviceProperty(device, RTC_DEVICE_PROPERTY_VERSION_MAJOR),
           (int)rtcGetDeviceProperty(device, RTC_DEVICE_PROPERTY_VERSION_MINOR),
           (int)rtcGetDeviceProperty(device, RTC_DEVICE_PROPERTY_VERSION_PATCH), RTC_VERSION_STRING, repeat);

    rtcReleaseScene(scene);
    rtcReleaseDevice(device);
    free(t), free(tid), free(rays), free(faces), free(verts);
    return 0;
}
