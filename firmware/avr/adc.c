/* ADC bursts, interrupt driven: Timer1's tick starts a burst of n triples (x, y, z, x, y, z...,
 * the order device_sim's conversions have), the ADC interrupt adds each code to its channel's
 * sum and starts the next conversion, and the main loop picks up the sums when the burst ends.
 * The rest calibration is a burst of 1024 triples into the same 32-bit sums. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "board.h"

#define ADMUX_REF ((1 << REFS1) | (1 << REFS0)) /* internal 2.56 V */
#define ADC_MAX_CODE 1023u

static volatile uint32_t sums[3];
static volatile uint16_t remaining;  /* triples still to convert */
static volatile uint8_t channel;
static volatile uint8_t active, done, saturated;

void adc_init(void)
{
    ADMUX = ADMUX_REF;
    ADCSRA = (1 << ADEN) | (1 << ADIE) | ADC_PRESCALER_BITS;
}

uint32_t adc_burst_us(uint16_t triples)
{
    uint32_t cycles = (uint32_t)triples * 3u * ADC_CLOCKS_PER_CONVERSION * ADC_PRESCALER;
    return cycles / (F_CPU / 1000000UL) + 1u;
}

void adc_start_burst(uint16_t triples)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        sums[0] = sums[1] = sums[2] = 0;
        remaining = triples;
        channel = 0;
        done = 0;
        active = 1;
        ADMUX = ADMUX_REF;
        ADCSRA |= (1 << ADSC);
    }
}

uint8_t adc_busy(void) { return active; }

uint8_t adc_pending(void) { return done; }

void adc_cancel(void)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        active = 0; /* a conversion in flight completes and is ignored */
        done = 0;
    }
}

uint8_t adc_burst_done(uint32_t out[3])
{
    uint8_t ready = 0;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        if (done) {
            out[0] = sums[0];
            out[1] = sums[1];
            out[2] = sums[2];
            done = 0;
            ready = 1;
        }
    }
    return ready;
}

uint8_t adc_take_saturated(void)
{
    uint8_t s;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        s = saturated;
        saturated = 0;
    }
    return s;
}

ISR(ADC_vect)
{
    uint16_t code = ADC; /* ADCL then ADCH */
    if (!active)
        return;
    if (code == 0 || code == ADC_MAX_CODE)
        saturated = 1;
    sums[channel] += code;
    if (++channel == 3) {
        channel = 0;
        if (--remaining == 0) {
            active = 0;
            done = 1;
            return;
        }
    }
    ADMUX = ADMUX_REF | channel;
    ADCSRA |= (1 << ADSC);
}
