/* See ab_proto.h. Every check mirrors protocol/uart.py and protocol/payload.py, in the same
 * order, so that both implementations refuse a bad frame with the same error kind. */
#include "ab_proto.h"

#include <string.h>

static const char *const ERROR_NAMES[AB_ERR_COUNT] = {
    "ok", "cobs", "crc", "length", "unknown_type", "identifier", "value", "overlong",
};

const char *ab_error_name(ab_result_t err)
{
    if (err < 0 || err >= AB_ERR_COUNT)
        return "none";
    return ERROR_NAMES[err];
}

uint16_t ab_crc16(const uint8_t *data, size_t len)
{
    uint16_t crc = 0xFFFFu; /* CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no xor out */
    while (len--) {
        crc ^= (uint16_t)(*data++) << 8;
        for (uint8_t bit = 0; bit < 8; bit++)
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return crc;
}

uint16_t ab_can_id(uint8_t type, uint8_t node) { return (uint16_t)(((uint16_t)type << 7) | (node & 0x7Fu)); }

void ab_can_split(uint16_t id, uint8_t *type, uint8_t *node)
{
    *type = (uint8_t)((id >> 7) & 0x0Fu);
    *node = (uint8_t)(id & 0x7Fu);
}

void ab_put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

void ab_put_u32(uint8_t *p, uint32_t v)
{
    ab_put_u16(p, (uint16_t)v);
    ab_put_u16(p + 2, (uint16_t)(v >> 16));
}

uint16_t ab_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

uint32_t ab_get_u32(const uint8_t *p) { return ab_get_u16(p) | ((uint32_t)ab_get_u16(p + 2) << 16); }

void ab_make_status(ab_frame_t *f, uint8_t node, const ab_status_t *st)
{
    f->type = AB_STATUS;
    f->node = node;
    f->payload[0] = st->version;
    f->payload[1] = st->mode;
    f->payload[2] = st->oversample;
    f->payload[3] = st->flags;
    ab_put_u32(f->payload + 4, st->period_us);
}

void ab_make_raw(ab_frame_t *f, uint8_t node, uint16_t seq, const uint16_t sums[3])
{
    f->type = AB_RAW_SAMPLE;
    f->node = node;
    ab_put_u16(f->payload, seq);
    for (uint8_t i = 0; i < 3; i++)
        ab_put_u16(f->payload + 2 + 2 * i, sums[i]);
}

void ab_make_integrator(ab_frame_t *f, uint8_t type, uint8_t node, uint16_t seq, uint8_t axis,
                        uint8_t flags, int32_t value)
{
    f->type = type;
    f->node = node;
    ab_put_u16(f->payload, seq);
    f->payload[2] = axis;
    f->payload[3] = flags;
    ab_put_u32(f->payload + 4, (uint32_t)value);
}

void ab_make_command(ab_frame_t *f, uint8_t node, const ab_command_t *cmd)
{
    f->type = AB_COMMAND;
    f->node = node;
    memset(f->payload, 0, AB_PAYLOAD_LEN);
    f->payload[0] = cmd->opcode;
    ab_put_u32(f->payload + 1, cmd->arg);
}

ab_result_t ab_check_command_arg(uint8_t opcode, uint32_t arg)
{
    switch (opcode) {
    case AB_OP_START:
    case AB_OP_STOP:
    case AB_OP_CALIBRATE:
    case AB_OP_RESET_INTEGRATOR:
    case AB_OP_REQUEST_STATUS:
        return arg == 0 ? AB_OK : AB_ERR_VALUE;
    case AB_OP_SET_MODE:
        return arg <= AB_MODE_POSITION ? AB_OK : AB_ERR_VALUE;
    case AB_OP_SET_OVERSAMPLE:
        return (arg >= AB_OVERSAMPLE_MIN && arg <= AB_OVERSAMPLE_MAX) ? AB_OK : AB_ERR_VALUE;
    case AB_OP_SET_PERIOD:
        return arg > 0 ? AB_OK : AB_ERR_VALUE;
    default:
        return AB_ERR_VALUE;
    }
}

ab_result_t ab_check_frame(const ab_frame_t *f, size_t payload_len)
{
    const uint8_t *p = f->payload;
    switch (f->type) {
    case AB_RAW_SAMPLE:
    case AB_STATUS:
    case AB_POSITION:
    case AB_VELOCITY:
        if (f->node < AB_NODE_MIN || f->node > AB_NODE_MAX)
            return AB_ERR_IDENTIFIER;
        break;
    case AB_COMMAND:
        if (f->node > AB_NODE_MAX)
            return AB_ERR_IDENTIFIER;
        break;
    default:
        return AB_ERR_UNKNOWN_TYPE;
    }
    if (payload_len != AB_PAYLOAD_LEN)
        return AB_ERR_LENGTH;
    switch (f->type) {
    case AB_STATUS:
        if (p[1] > AB_MODE_POSITION || p[2] < AB_OVERSAMPLE_MIN || p[2] > AB_OVERSAMPLE_MAX ||
            ab_get_u32(p + 4) == 0)
            return AB_ERR_VALUE;
        return AB_OK;
    case AB_COMMAND:
        if (p[5] || p[6] || p[7])
            return AB_ERR_VALUE;
        return ab_check_command_arg(p[0], ab_get_u32(p + 1));
    case AB_POSITION:
    case AB_VELOCITY:
        return p[2] > 2 ? AB_ERR_VALUE : AB_OK;
    default:
        return AB_OK;
    }
}

ab_result_t ab_parse_command(const ab_frame_t *f, ab_command_t *cmd)
{
    if (f->type != AB_COMMAND)
        return AB_ERR_UNKNOWN_TYPE;
    ab_result_t err = ab_check_frame(f, AB_PAYLOAD_LEN);
    if (err != AB_OK)
        return err;
    cmd->opcode = f->payload[0];
    cmd->arg = ab_get_u32(f->payload + 1);
    return AB_OK;
}

size_t ab_uart_encode(const ab_frame_t *f, uint8_t *out)
{
    uint8_t body[AB_BODY_MIN + AB_PAYLOAD_LEN];
    body[0] = f->type;
    body[1] = f->node;
    memcpy(body + 2, f->payload, AB_PAYLOAD_LEN);
    uint16_t crc = ab_crc16(body, 2 + AB_PAYLOAD_LEN);
    ab_put_u16(body + 2 + AB_PAYLOAD_LEN, crc);

    /* COBS: a 12-byte body never reaches the 254-byte block limit. */
    size_t code_at = 0, n = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < sizeof body; i++) {
        if (body[i] == 0) {
            out[code_at] = code;
            code_at = n++;
            code = 1;
        } else {
            out[n++] = body[i];
            code++;
        }
    }
    out[code_at] = code;
    out[n++] = 0;
    return n;
}

void ab_uart_rx_init(ab_uart_rx_t *rx)
{
    rx->len = 0;
    rx->discarding = 0;
}

/* COBS-decode rx->buf in place (the output is never longer than the input). Returns the
 * decoded length, or -1 when the bytes are not valid COBS. */
static int cobs_decode_in_place(uint8_t *buf, uint8_t len)
{
    uint8_t i = 0, n = 0;
    while (i < len) {
        uint8_t code = buf[i];
        if (code == 0 || (unsigned)i + code > len)
            return -1;
        for (uint8_t k = 1; k < code; k++) {
            if (buf[i + k] == 0)
                return -1;
            buf[n++] = buf[i + k];
        }
        i = (uint8_t)(i + code);
        if (code != 0xFF && i < len)
            buf[n++] = 0;
    }
    return n;
}

static ab_result_t finish_frame(ab_uart_rx_t *rx, ab_frame_t *out)
{
    int n = cobs_decode_in_place(rx->buf, rx->len);
    if (n < 0)
        return AB_ERR_COBS;
    if (n < (int)AB_BODY_MIN)
        return AB_ERR_LENGTH;
    uint16_t crc = ab_get_u16(rx->buf + n - 2);
    if (ab_crc16(rx->buf, (size_t)n - 2) != crc)
        return AB_ERR_CRC;
    size_t payload_len = (size_t)n - AB_BODY_MIN;
    out->type = rx->buf[0];
    out->node = rx->buf[1];
    memset(out->payload, 0, AB_PAYLOAD_LEN);
    memcpy(out->payload, rx->buf + 2, payload_len < AB_PAYLOAD_LEN ? payload_len : AB_PAYLOAD_LEN);
    return ab_check_frame(out, payload_len);
}

ab_result_t ab_uart_rx_byte(ab_uart_rx_t *rx, uint8_t byte, ab_frame_t *out)
{
    if (byte == 0) {
        ab_result_t res = AB_NONE;
        if (!rx->discarding && rx->len > 0)
            res = finish_frame(rx, out);
        rx->len = 0;
        rx->discarding = 0;
        return res;
    }
    if (rx->discarding)
        return AB_NONE;
    if (rx->len >= AB_ENCODED_MAX) {
        rx->len = 0;
        rx->discarding = 1; /* reported once; everything up to the next 0x00 is dropped */
        return AB_ERR_OVERLONG;
    }
    rx->buf[rx->len++] = byte;
    return AB_NONE;
}
