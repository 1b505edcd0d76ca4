/* accelbridge wire protocol v1 (protocol/SPEC.md) in portable C: payload layouts, CAN
 * identifiers, UART framing (COBS + CRC-16/CCITT-FALSE) and an incremental UART decoder.
 *
 * No I/O and no AVR headers: the same file builds for the AT90CAN128, the simavr target and
 * the host tests (tests/firmware/test_core.py, through firmware/host/ab_probe.c), which check
 * it against protocol/vectors.json.
 * Multi-byte fields are little-endian, written byte by byte, so the host's endianness does not
 * matter.
 */
#ifndef AB_PROTO_H
#define AB_PROTO_H

#include <stddef.h>
#include <stdint.h>

#define AB_VERSION 1u
#define AB_PAYLOAD_LEN 8u
#define AB_BODY_MIN 4u      /* type + node + crc, empty payload */
#define AB_BODY_MAX 64u
#define AB_ENCODED_MAX 65u  /* a COBS-encoded body, delimiter not counted */
#define AB_UART_FRAME_LEN (AB_BODY_MIN + AB_PAYLOAD_LEN + 2u) /* 8-byte payload: COBS + delimiter */
#define AB_NODE_BROADCAST 0u
#define AB_NODE_MIN 1u
#define AB_NODE_MAX 127u
#define AB_OVERSAMPLE_MIN 1u
#define AB_OVERSAMPLE_MAX 64u

enum ab_type { AB_COMMAND = 1, AB_STATUS = 2, AB_RAW_SAMPLE = 3, AB_POSITION = 4, AB_VELOCITY = 5 };
enum ab_mode { AB_MODE_IDLE = 0, AB_MODE_RAW = 1, AB_MODE_POSITION = 2 };
enum ab_opcode {
    AB_OP_START = 1,
    AB_OP_STOP = 2,
    AB_OP_SET_MODE = 3,
    AB_OP_SET_PERIOD = 4,
    AB_OP_SET_OVERSAMPLE = 5,
    AB_OP_CALIBRATE = 6,
    AB_OP_RESET_INTEGRATOR = 7,
    AB_OP_REQUEST_STATUS = 8,
};
enum ab_status_flag {
    AB_ST_CALIBRATED = 1u << 0,
    AB_ST_STREAMING = 1u << 1,
    AB_ST_LISTING_COMPATIBLE = 1u << 2,
    AB_ST_BOOTED = 1u << 3,
    AB_ST_SATURATED = 1u << 4,
    AB_ST_OVERFLOW = 1u << 5,
};
enum ab_integrator_flag { AB_INT_MOVEMENT_END = 1u << 0, AB_INT_WRAPPED = 1u << 1 };

/* Why a frame was refused; the names are SPEC.md's error kinds (ab_error_name). */
typedef enum {
    AB_OK = 0,
    AB_ERR_COBS,
    AB_ERR_CRC,
    AB_ERR_LENGTH,
    AB_ERR_UNKNOWN_TYPE,
    AB_ERR_IDENTIFIER,
    AB_ERR_VALUE,
    AB_ERR_OVERLONG,
    AB_ERR_COUNT,
    AB_NONE = -1, /* ab_uart_rx_byte: nothing complete yet */
} ab_result_t;

typedef struct {
    uint8_t type;
    uint8_t node;
    uint8_t payload[AB_PAYLOAD_LEN];
} ab_frame_t;

typedef struct {
    uint8_t version, mode, oversample, flags;
    uint32_t period_us;
} ab_status_t;

typedef struct {
    uint8_t opcode;
    uint32_t arg;
} ab_command_t;

const char *ab_error_name(ab_result_t err);

uint16_t ab_crc16(const uint8_t *data, size_t len);

/* CAN 2.0A identifier (type << 7) | node, and its inverse. */
uint16_t ab_can_id(uint8_t type, uint8_t node);
void ab_can_split(uint16_t id, uint8_t *type, uint8_t *node);

void ab_put_u16(uint8_t *p, uint16_t v);
void ab_put_u32(uint8_t *p, uint32_t v);
uint16_t ab_get_u16(const uint8_t *p);
uint32_t ab_get_u32(const uint8_t *p);

void ab_make_status(ab_frame_t *f, uint8_t node, const ab_status_t *st);
void ab_make_raw(ab_frame_t *f, uint8_t node, uint16_t seq, const uint16_t sums[3]);
void ab_make_integrator(ab_frame_t *f, uint8_t type, uint8_t node, uint16_t seq, uint8_t axis,
                        uint8_t flags, int32_t value);
void ab_make_command(ab_frame_t *f, uint8_t node, const ab_command_t *cmd);

/* Check a received frame as SPEC.md does (type, node range, field values); payload_len is
 * the number of payload bytes the transport delivered. */
ab_result_t ab_check_frame(const ab_frame_t *f, size_t payload_len);
ab_result_t ab_parse_command(const ab_frame_t *f, ab_command_t *cmd);
ab_result_t ab_check_command_arg(uint8_t opcode, uint32_t arg);

/* out must hold AB_UART_FRAME_LEN bytes; returns the length written, delimiter included. */
size_t ab_uart_encode(const ab_frame_t *f, uint8_t *out);

/* Incremental UART decoder: feed one byte at a time. Returns AB_NONE until a delimiter ends a
 * frame, then AB_OK with *out filled or the error kind of the refused frame. */
typedef struct {
    uint8_t buf[AB_ENCODED_MAX];
    uint8_t len;
    uint8_t discarding;
} ab_uart_rx_t;

void ab_uart_rx_init(ab_uart_rx_t *rx);
ab_result_t ab_uart_rx_byte(ab_uart_rx_t *rx, uint8_t byte, ab_frame_t *out);

#endif
