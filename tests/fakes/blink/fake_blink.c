/* A stand-in for Meadowlark's Blink_C_wrapper: the same exported symbols and signatures as
 * one SDK variant (chosen at compile time, -DCREATE_FORM=0|1|2|8 -DWRITE_FORM=...), recording
 * every call and failing on demand. Test-only functions start with fake_. */
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifdef _WIN32
#define EXPORT __declspec(dllexport)
#else
#define EXPORT __attribute__((visibility("default")))
#endif

#define HDMI2 1
#define HDMI3 2
#define SIZE6 3
#define PLUS6 4
#define THREE 5
#define EIGHT 6
#if WRITE_FORM == HDMI2 || WRITE_FORM == HDMI3
#define IS_HDMI 1
#else
#define IS_HDMI 0
#endif

static char log_buf[1 << 20];
static size_t log_len;
static char last_error[256] = "";
static int created, busy, writes, boards = 1, width = 1920, height = 1152, depth = 8, serial = 5758;
static double temperature = 31.5;
static unsigned char *image;
static struct { char name[64]; int nth, seen; } failures[16];
static int n_failures;

static void record(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
#include <stdarg.h>
static void record(const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    if (log_len < sizeof log_buf - 256) {
        log_len += vsnprintf(log_buf + log_len, sizeof log_buf - log_len, fmt, ap);
        log_buf[log_len++] = '\n';
        log_buf[log_len] = 0;
    }
    va_end(ap);
}

/* True when this call of `name` is one asked to fail: the nth call since fake_fail (0: every call). */
static int failing(const char *name) {
    for (int i = 0; i < n_failures; i++) {
        if (strcmp(failures[i].name, name) != 0) continue;
        failures[i].seen++;
        if (failures[i].nth == 0 || failures[i].seen == failures[i].nth) {
            snprintf(last_error, sizeof last_error, "fake failure of %s", name);
            record("  -> FAIL");
            return 1;
        }
    }
    return 0;
}

static int alive(void) {
    if (!created) {
        snprintf(last_error, sizeof last_error, "SDK not created");
        record("  -> NOT CREATED");
    }
    return created;
}

/* -- test controls ---------------------------------------------------------------------- */
EXPORT const char *fake_log(void) { return log_buf; }
EXPORT void fake_reset(void) {
    log_len = 0; log_buf[0] = 0; n_failures = 0; busy = 0; writes = 0; created = 0;
    boards = 1; width = 1920; height = 1152; depth = 8; temperature = 31.5; last_error[0] = 0;
}
EXPORT void fake_fail(const char *name, int nth) {
    if (n_failures < 16) {
        snprintf(failures[n_failures].name, sizeof failures[0].name, "%s", name);
        failures[n_failures].seen = 0;
        failures[n_failures++].nth = nth;
    }
}
EXPORT void fake_set(const char *key, double value) {
    if (!strcmp(key, "boards")) boards = (int)value;
    else if (!strcmp(key, "width")) width = (int)value;
    else if (!strcmp(key, "height")) height = (int)value;
    else if (!strcmp(key, "depth")) depth = (int)value;
    else if (!strcmp(key, "temperature")) temperature = value;
}
EXPORT const unsigned char *fake_image(void) { return image; }
EXPORT int fake_writes(void) { return writes; }
EXPORT int fake_created(void) { return created; }

/* -- the SDK ------------------------------------------------------------------------------ */
static void construct(unsigned int *n_boards, int *ok) {
    if (failing("Create_SDK")) { if (ok) *ok = 0; if (n_boards) *n_boards = 0; return; }
    created = 1; busy = 0;
    free(image);
    image = calloc((size_t)width * height, 1);
    if (ok) *ok = 1;
    if (n_boards) *n_boards = boards;
}

#if CREATE_FORM == 0
EXPORT void Create_SDK(void) { record("Create_SDK()"); construct(NULL, NULL); }
#elif CREATE_FORM == 1
EXPORT void Create_SDK(bool cpp_or_python) { record("Create_SDK(%d)", cpp_or_python); construct(NULL, NULL); }
#elif CREATE_FORM == 2
EXPORT void Create_SDK(unsigned int *n_boards_found, int *constructed_ok) {
    record("Create_SDK(n_boards*, ok*)"); construct(n_boards_found, constructed_ok);
}
#else
EXPORT void Create_SDK(unsigned int bit_depth, unsigned int *n_boards_found, int *constructed_ok, int is_nematic_type,
                       int RAM_write_enable, int use_GPU_if_available, int max_transient_frames, char *lut) {
    record("Create_SDK(%u, n_boards*, ok*, %d, %d, %d, %d, %s)", bit_depth, is_nematic_type, RAM_write_enable,
           use_GPU_if_available, max_transient_frames, lut ? lut : "NULL");
    construct(n_boards_found, constructed_ok);
}
#endif

EXPORT void Delete_SDK(void) { record("Delete_SDK()"); created = 0; busy = 0; }

static int write_common(int board, const unsigned char *data, long size) {
    if (!alive()) return 0;
    if (!IS_HDMI && board != 1 && board > boards) { snprintf(last_error, sizeof last_error, "no board %d", board); return 0; }
    if (size >= 0 && size != (long)width * height) {
        snprintf(last_error, sizeof last_error, "image_size %ld, expected %d", size, width * height);
        record("  -> BAD SIZE");
        return 0;
    }
    if (busy) {
        snprintf(last_error, sizeof last_error, "Write_image before ImageWriteComplete");
        record("  -> BUSY");
        return 0;
    }
    if (failing("Write_image")) return 0;
    memcpy(image, data, (size_t)width * height);
    writes++;
    busy = !IS_HDMI;
    return 1;
}

#if WRITE_FORM == HDMI2
EXPORT int Write_image(unsigned char *image_data, int is_8_bit) {
    record("Write_image(image, %d)", is_8_bit); return write_common(1, image_data, -1);
}
#elif WRITE_FORM == HDMI3
EXPORT int Write_image(int board, unsigned char *image_data, int is_8_bit) {
    record("Write_image(%d, image, %d)", board, is_8_bit); return write_common(board, image_data, -1);
}
#elif WRITE_FORM == SIZE6
EXPORT int Write_image(int board, unsigned char *image, unsigned int image_size, int wait_for_trigger,
                       int external_pulse, unsigned int trigger_timeout_ms) {
    record("Write_image(%d, image, %u, %d, %d, %u)", board, image_size, wait_for_trigger, external_pulse,
           trigger_timeout_ms);
    return write_common(board, image, image_size);
}
#elif WRITE_FORM == PLUS6
EXPORT int Write_image(int board, unsigned char *image, int wait_for_trigger, int flip_immediate, int output_pulse,
                       unsigned int trigger_timeout_ms) {
    record("Write_image(%d, image, %d, %d, %d, %u)", board, wait_for_trigger, flip_immediate, output_pulse,
           trigger_timeout_ms);
    return write_common(board, image, -1);
}
#elif WRITE_FORM == THREE
static int wait_trigger = -1, flip_immediate = -1, output_pulse = -1;
EXPORT int Write_image(int board, unsigned char *image, unsigned int trigger_timeout_ms) {
    record("Write_image(%d, image, %u)", board, trigger_timeout_ms);
    if (wait_trigger < 0 || flip_immediate < 0 || output_pulse < 0) {
        snprintf(last_error, sizeof last_error, "trigger mode not set"); return 0;
    }
    return write_common(board, image, -1);
}
EXPORT int SetWaitForTrigger(int board, bool v) { record("SetWaitForTrigger(%d, %d)", board, v); wait_trigger = v; return alive(); }
EXPORT int SetFlipImmediate(int board, bool v) { record("SetFlipImmediate(%d, %d)", board, v); flip_immediate = v; return alive(); }
EXPORT int SetOutputPulse(int board, bool v) { record("SetOutputPulse(%d, %d)", board, v); output_pulse = v; return alive(); }
#else
EXPORT int Write_image(int board, unsigned char *image, unsigned int image_size, int wait_for_trigger,
                       int flip_immediate, int output_pulse_image_flip, int output_pulse_image_refresh,
                       unsigned int trigger_timeout_ms) {
    record("Write_image(%d, image, %u, %d, %d, %d, %d, %u)", board, image_size, wait_for_trigger, flip_immediate,
           output_pulse_image_flip, output_pulse_image_refresh, trigger_timeout_ms);
    return write_common(board, image, image_size);
}
#endif

static int load_lut(const char *path) {
    if (!alive()) return 0;
    if (failing("Load_LUT")) return 0;
    FILE *f = fopen(path, "r");
    if (!f) { snprintf(last_error, sizeof last_error, "cannot open LUT %s", path); return 0; }
    fclose(f);
    return 1;
}

#if IS_HDMI
EXPORT int Load_lut(char *file_path) { record("Load_lut(%s)", file_path); return load_lut(file_path); }
EXPORT float Get_SLMTemp(void) { record("Get_SLMTemp()"); return (float)temperature; }
EXPORT int Get_Width(void) { record("Get_Width()"); return width; }
EXPORT int Get_Height(void) { record("Get_Height()"); return height; }
EXPORT int Get_Depth(void) { record("Get_Depth()"); return depth; }
#else
EXPORT int ImageWriteComplete(int board, unsigned int trigger_timeout_ms) {
    record("ImageWriteComplete(%d, %u)", board, trigger_timeout_ms);
    if (!alive()) return 0;
    busy = 0;
    if (failing("ImageWriteComplete")) return 0;
    return 1;
}
EXPORT int Load_LUT_file(int board, char *LUT_file) { record("Load_LUT_file(%d, %s)", board, LUT_file); return load_lut(LUT_file); }
EXPORT double Read_SLM_temperature(int board) { record("Read_SLM_temperature(%d)", board); return temperature; }
EXPORT int Get_image_width(int board) { record("Get_image_width(%d)", board); return width; }
EXPORT int Get_image_height(int board) { record("Get_image_height(%d)", board); return height; }
EXPORT int Get_image_depth(int board) { record("Get_image_depth(%d)", board); return depth; }
EXPORT int Read_Serial_Number(int board) { record("Read_Serial_Number(%d)", board); return serial; }
EXPORT const char *Get_last_error_message(void) { return last_error; }
EXPORT void SLM_power(int power_state) { record("SLM_power(%d)", power_state); }
#endif
