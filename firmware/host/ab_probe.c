/* A line-oriented driver of the portable core, for the host tests (tests/firmware/).
 *
 * The tests hold the expectations (protocol/vectors.json, device_sim's emulation); this
 * program only answers, one output line per request line, so that both test suites read the
 * one source of vectors. Requests (hex without spaces, numbers in decimal):
 *
 *   crc HEX                          -> crc 0xXXXX
 *   encode TYPE NODE PAYLOAD         -> can 0xIII PAYLOAD uart HEX
 *   decode HEX                       -> one "frame TYPE NODE PAYLOAD" or "error KIND" per event, then "end"
 *   can ID PAYLOAD                   -> "frame ..." or "error KIND" (CAN: type and node from the id)
 *   calibrate SX SY SZ               -> zero ZX ZY ZZ             (sums of 1024 conversions)
 *   oversample N                     -> ok
 *   sample SX SY SZ                  -> one line per frame the device sends: "frame TYPE NODE PAYLOAD"
 *                                       (or "none" when not streaming)
 *   command NODE PAYLOAD             -> actions BITS, then the STATUS frame if one is due
 *   status                           -> frame 2 NODE PAYLOAD
 *   init NODE MODE OVERSAMPLE PERIOD -> ok (a fresh device with that configuration)
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../core/ab_device.h"
#include "../core/ab_proto.h"

static size_t parse_hex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    while (s[0] && s[1] && n < cap) {
        unsigned v;
        if (sscanf(s, "%2x", &v) != 1)
            break;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

static void print_hex(const uint8_t *p, size_t n)
{
    for (size_t i = 0; i < n; i++)
        printf("%02x", p[i]);
}

static void print_frame(const ab_frame_t *f)
{
    printf("frame %u %u ", f->type, f->node);
    print_hex(f->payload, AB_PAYLOAD_LEN);
    printf("\n");
}

int main(void)
{
    static char line[4096];
    static uint8_t bytes[2048];
    ab_device_t dev;
    ab_config_t cfg;
    ab_config_default(&cfg);
    ab_device_init(&dev, &cfg);

    while (fgets(line, sizeof line, stdin)) {
        char verb[32], a[2048], b[2048];
        unsigned u1, u2, u3, u4;
        a[0] = b[0] = 0;
        if (sscanf(line, "%31s", verb) != 1)
            continue;
        const char *rest = line + strlen(verb);
        if (!strcmp(verb, "crc") && sscanf(rest, "%2047s", a) == 1) {
            size_t n = parse_hex(a, bytes, sizeof bytes);
            printf("crc 0x%04X\n", ab_crc16(bytes, n));
        } else if (!strcmp(verb, "encode") && sscanf(rest, "%u %u %2047s", &u1, &u2, a) == 3) {
            ab_frame_t f = {.type = (uint8_t)u1, .node = (uint8_t)u2};
            parse_hex(a, f.payload, AB_PAYLOAD_LEN);
            uint8_t out[AB_UART_FRAME_LEN];
            size_t n = ab_uart_encode(&f, out);
            printf("can 0x%03X ", ab_can_id(f.type, f.node));
            print_hex(f.payload, AB_PAYLOAD_LEN);
            printf(" uart ");
            print_hex(out, n);
            printf("\n");
        } else if (!strcmp(verb, "decode") && sscanf(rest, "%2047s", a) == 1) {
            size_t n = parse_hex(a, bytes, sizeof bytes);
            ab_uart_rx_t rx;
            ab_uart_rx_init(&rx);
            for (size_t i = 0; i < n; i++) { /* one byte at a time, as the USART delivers */
                ab_frame_t f;
                ab_result_t r = ab_uart_rx_byte(&rx, bytes[i], &f);
                if (r == AB_OK)
                    print_frame(&f);
                else if (r != AB_NONE)
                    printf("error %s\n", ab_error_name(r));
            }
            printf("end\n");
        } else if (!strcmp(verb, "can") && sscanf(rest, "%x %2047s", &u1, a) == 2) {
            ab_frame_t f;
            memset(&f, 0, sizeof f);
            ab_can_split((uint16_t)u1, &f.type, &f.node);
            size_t n = parse_hex(a, bytes, sizeof bytes);
            memcpy(f.payload, bytes, n < AB_PAYLOAD_LEN ? n : AB_PAYLOAD_LEN);
            ab_result_t r = ab_check_frame(&f, n);
            if (r == AB_OK)
                print_frame(&f);
            else
                printf("error %s\n", ab_error_name(r));
        } else if (!strcmp(verb, "calibrate") && sscanf(rest, "%u %u %u", &u1, &u2, &u3) == 3) {
            uint32_t sums[3] = {u1, u2, u3};
            ab_device_calibrated(&dev, sums);
            printf("zero %u %u %u\n", dev.integ.zero[0], dev.integ.zero[1], dev.integ.zero[2]);
        } else if (!strcmp(verb, "sample") && sscanf(rest, "%u %u %u", &u1, &u2, &u3) == 3) {
            uint16_t sums[3] = {(uint16_t)u1, (uint16_t)u2, (uint16_t)u3};
            ab_frame_t frames[AB_FRAMES_PER_SAMPLE_MAX];
            uint8_t n = ab_device_sample(&dev, sums, frames);
            if (n == 0)
                printf("none\n");
            for (uint8_t i = 0; i < n; i++)
                print_frame(&frames[i]);
        } else if (!strcmp(verb, "command") && sscanf(rest, "%u %2047s", &u1, a) == 2) {
            ab_frame_t f = {.type = AB_COMMAND, .node = (uint8_t)u1};
            parse_hex(a, f.payload, AB_PAYLOAD_LEN);
            uint8_t act = ab_device_command(&dev, &f);
            printf("actions %u\n", act);
            if (act & AB_ACT_SEND_STATUS) {
                ab_frame_t st;
                ab_device_status(&dev, &st);
                print_frame(&st);
            }
        } else if (!strcmp(verb, "status")) {
            ab_frame_t st;
            ab_device_status(&dev, &st);
            print_frame(&st);
        } else if (!strcmp(verb, "init") && sscanf(rest, "%u %u %u %u", &u1, &u2, &u3, &u4) == 4) {
            ab_config_t c = {.node = (uint8_t)u1, .mode = (uint8_t)u2, .oversample = (uint8_t)u3, .period_us = u4};
            ab_device_init(&dev, &c);
            printf("ok\n");
        } else {
            printf("bad request\n");
        }
        fflush(stdout);
    }
    return 0;
}
