/* The board's logic without its hardware: the seed algorithm done right (rest calibration,
 * dead band, trapezoid-like integration after Freescale AN3397, movement-end check) and the
 * protocol state machine (commands, STATUS, sample frames). avr/main.c wires it to the ADC,
 * Timer1, the USART and the CAN controller; tests/firmware/test_core.py runs it on the host
 * (through host/ab_probe.c) against device_sim/firmware.py, which it must match bit for bit.
 *
 * Integer semantics, as in device_sim: averaged counts are sum / n (floor, sums are never
 * negative), the rest reference is (sum of 1024 conversions) >> 10, halving is a floor
 * (arithmetic shift), and the integrators are 32-bit two's complement that wrap.
 */
#ifndef AB_DEVICE_H
#define AB_DEVICE_H

#include <stdint.h>

#include "ab_proto.h"

#define AB_DEAD_BAND 3             /* |a| <= 3 counts is read as 0 (the seed's MINNOZERO) */
#define AB_ZEROS_TO_STOP 25        /* more zero samples in a row zero the velocity (ZEROTOSTOP) */
#define AB_CALIBRATION_CONVERSIONS 1024u
#define AB_CALIBRATION_SHIFT 10
#define AB_FRAMES_PER_SAMPLE_MAX 6 /* position mode: POSITION x,y,z then VELOCITY x,y,z */

typedef struct {
    int32_t a, v, p;
    uint8_t zeros;
} ab_axis_t;

typedef struct {
    uint16_t zero[3];
    ab_axis_t axis[3];
} ab_integrator_t;

typedef struct {
    int32_t position[3], velocity[3];
    uint8_t movement_end[3], wrapped[3];
} ab_step_t;

void ab_integrator_calibrate(ab_integrator_t *in, const uint32_t sums_1024[3]);
void ab_integrator_reset(ab_integrator_t *in);
int32_t ab_acceleration(const ab_integrator_t *in, uint16_t sum, uint8_t oversample, uint8_t axis);
void ab_integrator_step(ab_integrator_t *in, const uint16_t sums[3], uint8_t oversample, ab_step_t *out);

/* What the hardware layer must do after a command. */
enum ab_action {
    AB_ACT_SEND_STATUS = 1u << 0,
    AB_ACT_RESTART_SAMPLING = 1u << 1, /* period or oversample changed, or START */
    AB_ACT_CALIBRATE = 1u << 2,        /* run the 1024-conversion rest calibration */
    AB_ACT_SAVE_CONFIG = 1u << 3,      /* mode, period or oversample changed: write EEPROM */
};

typedef struct {
    uint8_t node, mode, oversample;
    uint32_t period_us;
} ab_config_t;

typedef struct {
    ab_config_t cfg;
    uint8_t streaming, calibrated, booted, saturated, overflow;
    uint16_t seq;
    ab_integrator_t integ;
} ab_device_t;

/* Defaults for an erased EEPROM: node 1, raw mode, the seed's 64 conversions and 53920 us. */
void ab_config_default(ab_config_t *cfg);
void ab_device_init(ab_device_t *dev, const ab_config_t *cfg);

/* Accept or ignore one received frame; returns the ab_action bits (0: not for this node, or
 * refused). period_us for SET_PERIOD is stored as asked; the hardware layer replaces it with
 * the period it can realise before the STATUS goes out. */
uint8_t ab_device_command(ab_device_t *dev, const ab_frame_t *frame);

/* The rest calibration finished with these sums of 1024 conversions per axis. */
void ab_device_calibrated(ab_device_t *dev, const uint32_t sums_1024[3]);

/* One sample's sums of n conversions: fills frames, returns how many (0 when not streaming). */
uint8_t ab_device_sample(ab_device_t *dev, const uint16_t sums[3], ab_frame_t *frames);

/* A STATUS for now; clears the BOOTED, SATURATED and OVERFLOW latches, as SPEC.md says. */
void ab_device_status(ab_device_t *dev, ab_frame_t *frame);

#endif
