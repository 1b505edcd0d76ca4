/* See ab_device.h. The integer rules are device_sim/firmware.py's (listing_compatible off). */
#include "ab_device.h"

#include <string.h>

#define SEED_PERIOD_US 53920u

static int64_t floor_half(int64_t x) { return (x - (x & 1)) / 2; } /* x >> 1 without relying on C's signed shift */

static int32_t wrap32(int64_t x) { return (int32_t)(uint32_t)(uint64_t)x; }

void ab_integrator_reset(ab_integrator_t *in) { memset(in->axis, 0, sizeof in->axis); }

void ab_integrator_calibrate(ab_integrator_t *in, const uint32_t sums_1024[3])
{
    for (uint8_t i = 0; i < 3; i++)
        in->zero[i] = (uint16_t)(sums_1024[i] >> AB_CALIBRATION_SHIFT);
    ab_integrator_reset(in);
}

int32_t ab_acceleration(const ab_integrator_t *in, uint16_t sum, uint8_t oversample, uint8_t axis)
{
    int32_t a = (int32_t)(sum / oversample) - (int32_t)in->zero[axis];
    return (a >= -AB_DEAD_BAND && a <= AB_DEAD_BAND) ? 0 : a;
}

void ab_integrator_step(ab_integrator_t *in, const uint16_t sums[3], uint8_t oversample, ab_step_t *out)
{
    for (uint8_t i = 0; i < 3; i++) {
        ab_axis_t *st = &in->axis[i];
        int32_t a1 = ab_acceleration(in, sums[i], oversample, i);
        int64_t v_exact = (int64_t)st->v + st->a + floor_half((int64_t)a1 - st->a);
        int32_t v1 = wrap32(v_exact);
        int64_t p_exact = (int64_t)st->p + st->v + floor_half((int64_t)v1 - st->v);
        int32_t p1 = wrap32(p_exact);
        out->wrapped[i] = (v1 != v_exact) || (p1 != p_exact);
        out->movement_end[i] = 0;
        if (a1 == 0) {
            if (st->zeros <= AB_ZEROS_TO_STOP)
                st->zeros++; /* saturates: only "more than 25" matters */
        } else {
            st->zeros = 0;
        }
        if (st->zeros > AB_ZEROS_TO_STOP) {
            v1 = 0;
            out->movement_end[i] = 1;
        }
        st->a = a1;
        st->v = v1;
        st->p = p1;
        out->position[i] = p1;
        out->velocity[i] = v1;
    }
}

void ab_config_default(ab_config_t *cfg)
{
    cfg->node = 1;
    cfg->mode = AB_MODE_RAW;
    cfg->oversample = 64;
    cfg->period_us = SEED_PERIOD_US;
}

void ab_device_init(ab_device_t *dev, const ab_config_t *cfg)
{
    memset(dev, 0, sizeof *dev);
    dev->cfg = *cfg;
    dev->streaming = cfg->mode != AB_MODE_IDLE;
    dev->booted = 1;
}

uint8_t ab_device_command(ab_device_t *dev, const ab_frame_t *frame)
{
    ab_command_t cmd;
    if (frame->type != AB_COMMAND || (frame->node != AB_NODE_BROADCAST && frame->node != dev->cfg.node))
        return 0;
    if (ab_parse_command(frame, &cmd) != AB_OK)
        return 0;
    uint8_t act = AB_ACT_SEND_STATUS;
    switch (cmd.opcode) {
    case AB_OP_START:
        dev->streaming = dev->cfg.mode != AB_MODE_IDLE;
        act |= AB_ACT_RESTART_SAMPLING;
        break;
    case AB_OP_STOP:
        dev->streaming = 0;
        break;
    case AB_OP_SET_MODE:
        dev->cfg.mode = (uint8_t)cmd.arg;
        dev->streaming = dev->streaming && dev->cfg.mode != AB_MODE_IDLE;
        ab_integrator_reset(&dev->integ);
        act |= AB_ACT_SAVE_CONFIG;
        break;
    case AB_OP_SET_PERIOD:
        dev->cfg.period_us = cmd.arg;
        act |= AB_ACT_RESTART_SAMPLING | AB_ACT_SAVE_CONFIG;
        break;
    case AB_OP_SET_OVERSAMPLE:
        dev->cfg.oversample = (uint8_t)cmd.arg;
        act |= AB_ACT_RESTART_SAMPLING | AB_ACT_SAVE_CONFIG;
        break;
    case AB_OP_CALIBRATE:
        act |= AB_ACT_CALIBRATE | AB_ACT_RESTART_SAMPLING;
        break;
    case AB_OP_RESET_INTEGRATOR:
        ab_integrator_reset(&dev->integ);
        break;
    default: /* AB_OP_REQUEST_STATUS */
        break;
    }
    return act;
}

void ab_device_calibrated(ab_device_t *dev, const uint32_t sums_1024[3])
{
    ab_integrator_calibrate(&dev->integ, sums_1024);
    dev->calibrated = 1;
    dev->seq = 0;
    dev->booted = 1;
}

uint8_t ab_device_sample(ab_device_t *dev, const uint16_t sums[3], ab_frame_t *frames)
{
    if (!dev->streaming)
        return 0;
    uint16_t seq = dev->seq++;
    if (dev->cfg.mode == AB_MODE_RAW) {
        ab_make_raw(&frames[0], dev->cfg.node, seq, sums);
        return 1;
    }
    ab_step_t step;
    ab_integrator_step(&dev->integ, sums, dev->cfg.oversample, &step);
    for (uint8_t i = 0; i < 3; i++) {
        dev->overflow |= step.wrapped[i];
        ab_make_integrator(&frames[i], AB_POSITION, dev->cfg.node, seq, i,
                           step.wrapped[i] ? AB_INT_WRAPPED : 0, step.position[i]);
        ab_make_integrator(&frames[3 + i], AB_VELOCITY, dev->cfg.node, seq, i,
                           step.movement_end[i] ? AB_INT_MOVEMENT_END : 0, step.velocity[i]);
    }
    return AB_FRAMES_PER_SAMPLE_MAX;
}

void ab_device_status(ab_device_t *dev, ab_frame_t *frame)
{
    ab_status_t st = {
        .version = AB_VERSION,
        .mode = dev->cfg.mode,
        .oversample = dev->cfg.oversample,
        .flags = 0,
        .period_us = dev->cfg.period_us,
    };
    if (dev->calibrated)
        st.flags |= AB_ST_CALIBRATED;
    if (dev->streaming)
        st.flags |= AB_ST_STREAMING;
    if (dev->booted)
        st.flags |= AB_ST_BOOTED;
    if (dev->saturated)
        st.flags |= AB_ST_SATURATED;
    if (dev->overflow)
        st.flags |= AB_ST_OVERFLOW;
    dev->booted = dev->saturated = dev->overflow = 0;
    ab_make_status(frame, dev->cfg.node, &st);
}
