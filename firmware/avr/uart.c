/* USART0, 8N1, interrupt driven both ways. A frame goes into the transmit ring whole or not at
 * all (a half-sent frame would cost the host the next one too); the receive ring hands bytes
 * to the main loop's incremental decoder. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "board.h"

#define BAUD_TOL 2
#include <util/setbaud.h>

#define TX_RING 256u /* 18 frames: three position-mode samples */
#define RX_RING 64u

static volatile uint8_t tx_buf[TX_RING];
static volatile uint8_t tx_head, tx_tail; /* uint8_t indices wrap at 256 == TX_RING */
static volatile uint8_t rx_buf[RX_RING];
static volatile uint8_t rx_head, rx_tail;
volatile uint16_t uart_tx_dropped, uart_rx_overrun;

void uart_init(void)
{
    UBRR0H = UBRRH_VALUE;
    UBRR0L = UBRRL_VALUE;
#if USE_2X
    UCSR0A = (1 << U2X0);
#else
    UCSR0A = 0;
#endif
    UCSR0C = (1 << UCSZ01) | (1 << UCSZ00);
    UCSR0B = (1 << RXEN0) | (1 << TXEN0) | (1 << RXCIE0);
}

uint8_t uart_send(const ab_frame_t *f)
{
    uint8_t bytes[AB_UART_FRAME_LEN];
    uint8_t n = (uint8_t)ab_uart_encode(f, bytes);
    uint8_t ok = 0;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        uint8_t used = (uint8_t)(tx_head - tx_tail);
        if ((uint16_t)used + n < TX_RING) {
            for (uint8_t i = 0; i < n; i++)
                tx_buf[tx_head++] = bytes[i];
            UCSR0B |= (1 << UDRIE0);
            ok = 1;
        } else {
            uart_tx_dropped++;
        }
    }
    return ok;
}

uint8_t uart_idle(void) { return tx_head == tx_tail; }

uint8_t uart_rx_pending(void) { return rx_head != rx_tail; }

int16_t uart_read(void)
{
    int16_t byte = -1;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        if (rx_head != rx_tail) {
            byte = rx_buf[rx_tail];
            rx_tail = (uint8_t)((rx_tail + 1) % RX_RING);
        }
    }
    return byte;
}

ISR(USART0_UDRE_vect)
{
    if (tx_head == tx_tail) {
        UCSR0B &= (uint8_t)~(1 << UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail++];
}

ISR(USART0_RX_vect)
{
    uint8_t byte = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1) % RX_RING);
    if (next == rx_tail) {
        uart_rx_overrun++; /* the decoder sees a broken frame and counts it; resync at the next 0x00 */
        return;
    }
    rx_buf[rx_head] = byte;
    rx_head = next;
}
