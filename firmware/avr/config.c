/* The node's configuration in EEPROM, 12 bytes at address 0 (firmware/README.md):
 *   0..1 magic "AB", 2 layout version 1, 3 node, 4 mode, 5 oversample, 6..9 period_us u32 LE,
 *   10..11 CRC-16/CCITT-FALSE of bytes 0..9, LE.
 * An erased or inconsistent EEPROM gives the defaults (ab_config_default). `avrdude -U
 * eeprom:w:...` with tools/ (see README) sets the node id, which no command changes. */
#include <avr/eeprom.h>

#include "board.h"

#define CONFIG_LEN 12u
#define LAYOUT_VERSION 1u

void config_load(ab_config_t *cfg)
{
    uint8_t b[CONFIG_LEN];
    eeprom_read_block(b, (const void *)0, CONFIG_LEN);
    ab_config_default(cfg);
    if (b[0] != 'A' || b[1] != 'B' || b[2] != LAYOUT_VERSION || ab_get_u16(b + 10) != ab_crc16(b, 10))
        return;
    uint32_t period = ab_get_u32(b + 6);
    if (b[3] < AB_NODE_MIN || b[3] > AB_NODE_MAX || b[4] > AB_MODE_POSITION || b[5] < AB_OVERSAMPLE_MIN ||
        b[5] > AB_OVERSAMPLE_MAX || period == 0)
        return;
    cfg->node = b[3];
    cfg->mode = b[4];
    cfg->oversample = b[5];
    cfg->period_us = period;
}

void config_save(const ab_config_t *cfg)
{
    uint8_t b[CONFIG_LEN] = {'A', 'B', LAYOUT_VERSION, cfg->node, cfg->mode, cfg->oversample};
    ab_put_u32(b + 6, cfg->period_us);
    ab_put_u16(b + 10, ab_crc16(b, 10));
    eeprom_update_block(b, (void *)0, CONFIG_LEN); /* writes only the bytes that changed */
}
