/* Reference firmware main loop: Timer1 ticks start ADC bursts; finished bursts become sample
 * frames through the portable core (core/ab_device.c); frames go out on the USART and, on the
 * AT90CAN128, on CAN; COMMANDs come in from both. A STATUS goes out at boot, after every
 * accepted command and once a second. The watchdog (2 s) resets a stuck loop. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>

#include "board.h"

/* Guard time on top of a burst's conversions: the ADC interrupt and the main loop's work. */
#define BURST_MARGIN_US(burst) ((burst) / 16u + 200u)

static ab_device_t dev;
static ab_uart_rx_t uart_rx;
volatile uint16_t sample_overruns, uart_rx_errors;

/* Some bootloaders leave the watchdog running: stop it before main, or a reset loops. */
void early_wdt_off(void) __attribute__((naked, used, section(".init3")));
void early_wdt_off(void)
{
    MCUSR = 0;
    wdt_disable();
}

static void send(const ab_frame_t *f)
{
    uart_send(f);
#ifdef AB_WITH_CAN
    can_send(f);
#endif
}

static void send_status(void)
{
    ab_frame_t f;
    dev.saturated |= adc_take_saturated();
    ab_device_status(&dev, &f);
    send(&f);
}

/* The period the hardware can realise for the asked one: no shorter than a burst. */
static void start_sampling(void)
{
    uint32_t burst = adc_burst_us(dev.cfg.oversample);
    uint32_t shortest = burst + BURST_MARGIN_US(burst);
    if (dev.cfg.period_us < shortest)
        dev.cfg.period_us = shortest;
    adc_cancel();
    dev.cfg.period_us = timer_start(dev.cfg.period_us);
}

static void calibrate(void)
{
    uint32_t sums[3];
    adc_cancel();
    adc_start_burst(AB_CALIBRATION_CONVERSIONS);
    while (!adc_burst_done(sums))
        wdt_reset();
    ab_device_calibrated(&dev, sums);
    adc_take_saturated(); /* a sample's SATURATED flag is about samples, not the calibration */
}

static void handle(const ab_frame_t *f)
{
    uint8_t act = ab_device_command(&dev, f);
    if (act & AB_ACT_CALIBRATE)
        calibrate();
    if (act & AB_ACT_RESTART_SAMPLING)
        start_sampling();
    if (act & AB_ACT_SAVE_CONFIG)
        config_save(&dev.cfg);
    if (act & AB_ACT_SEND_STATUS)
        send_status();
}

static void poll_commands(void)
{
    int16_t byte;
    ab_frame_t f;
    while ((byte = uart_read()) >= 0) {
        ab_result_t r = ab_uart_rx_byte(&uart_rx, (uint8_t)byte, &f);
        if (r == AB_OK)
            handle(&f);
        else if (r != AB_NONE)
            uart_rx_errors++;
    }
#ifdef AB_WITH_CAN
    while (can_receive(&f))
        if (ab_check_frame(&f, AB_PAYLOAD_LEN) == AB_OK)
            handle(&f);
#endif
}

static void poll_samples(void)
{
    uint32_t sums32[3];
    if (timer_take_tick() && dev.streaming) {
        if (adc_busy())
            sample_overruns++; /* cannot happen with the period clamp above; counted if it does */
        else
            adc_start_burst(dev.cfg.oversample);
    }
    if (adc_burst_done(sums32)) {
        uint16_t sums[3] = {(uint16_t)sums32[0], (uint16_t)sums32[1], (uint16_t)sums32[2]};
        ab_frame_t frames[AB_FRAMES_PER_SAMPLE_MAX];
        dev.saturated |= adc_take_saturated();
        uint8_t n = ab_device_sample(&dev, sums, frames);
        for (uint8_t i = 0; i < n; i++)
            send(&frames[i]);
    }
}

int main(void)
{
    ab_config_t cfg;
    config_load(&cfg);
    ab_device_init(&dev, &cfg);
    ab_uart_rx_init(&uart_rx);
    uart_init();
    adc_init();
#ifdef AB_WITH_CAN
    can_init(cfg.node);
#endif
    wdt_enable(WDTO_2S); /* the longest sleep is one period, at most 1 s */
    sei();

    calibrate();
    start_sampling();
    send_status();
    for (;;) {
        wdt_reset();
        poll_commands();
        poll_samples();
        if (timer_take_heartbeat())
            send_status();
#ifndef AB_WITH_CAN
        /* Without CAN every source of work is an interrupt: sleep until one fires. cli() first,
         * so that an interrupt between the check and the sleep cannot be missed (sei; sleep
         * runs the sleep before any interrupt). CAN is polled, so the board build never sleeps. */
        set_sleep_mode(SLEEP_MODE_IDLE);
        cli();
        if (!timer_pending() && !adc_pending() && !uart_rx_pending()) {
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        }
        sei();
#endif
    }
}
