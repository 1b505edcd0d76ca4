/* Timer1 in CTC mode ticks once per sample period. The smallest prescaler that fits the period
 * in 16 bits is chosen, so the realised period is the asked one rounded to the timer's
 * resolution (2 us at 4 MHz for periods up to 131 ms, so the seed's 53920 us exactly); STATUS reports
 * the realised period, which is the one the host must use. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "board.h"

#define HEARTBEAT_US 1000000UL

static volatile uint8_t ticks;
static volatile uint8_t heartbeat;
static volatile uint32_t since_heartbeat_us;
static uint32_t tick_us;

static const uint16_t PRESCALERS[] = {1, 8, 64, 256, 1024};

uint32_t timer_start(uint32_t period_us)
{
    const uint32_t cpu_per_us = F_CPU / 1000000UL;
    if (period_us > PERIOD_MAX_US)
        period_us = PERIOD_MAX_US;
    uint32_t cycles = period_us * cpu_per_us;
    uint8_t sel = 0;
    while (sel < 4 && cycles / PRESCALERS[sel] > 65536UL)
        sel++;
    uint32_t top = (cycles + PRESCALERS[sel] / 2) / PRESCALERS[sel];
    if (top == 0)
        top = 1;
    if (top > 65536UL)
        top = 65536UL;
    tick_us = (top * PRESCALERS[sel] + cpu_per_us / 2) / cpu_per_us;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        TCCR1B = 0;
        TCCR1A = 0;
        TCNT1 = 0;
        OCR1A = (uint16_t)(top - 1);
        TIFR1 = (1 << OCF1A);
        TIMSK1 = (1 << OCIE1A);
        TCCR1B = (1 << WGM12) | (uint8_t)(sel + 1); /* CS12:0 = 1..5 select the prescalers above */
        ticks = 0;
    }
    return tick_us;
}

uint8_t timer_take_tick(void)
{
    uint8_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        t = ticks;
        ticks = 0;
    }
    return t;
}

uint8_t timer_pending(void) { return ticks || heartbeat; }

uint8_t timer_take_heartbeat(void)
{
    uint8_t h;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        h = heartbeat;
        heartbeat = 0;
    }
    return h;
}

ISR(TIMER1_COMPA_vect)
{
    if (ticks < 255)
        ticks++;
    /* SPEC.md: a STATUS at least once a second. The heartbeat is due on the last tick before a
     * second would have passed since the previous one (every 18 ticks of the seed's 53920 us:
     * 0.971 s), not the first tick after it (which was every 1.0245 s). */
    since_heartbeat_us += tick_us;
    if (since_heartbeat_us + tick_us > HEARTBEAT_US) {
        since_heartbeat_us = 0;
        heartbeat = 1;
    }
}
