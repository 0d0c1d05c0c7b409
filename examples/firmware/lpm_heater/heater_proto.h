/* The heater line protocol, version 1: the device's side, in portable C99.
 *
 * No Arduino, no I/O, no clock of its own: the board feeds it received bytes and the
 * time in ms, and it calls back to write lines and to set a channel's duty. So the very
 * same file runs on the board (lpm_heater.ino), on a PC behind a pseudo-terminal
 * (../host/heater_host.c) and under Python's ctypes in the project's tests, which check
 * it byte for byte against the Python emulator (rt_estimator/rig/heater_device.py).
 * The protocol itself is specified in docs/real-rig.md.
 */
#ifndef HEATER_PROTO_H
#define HEATER_PROTO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define HP_PROTOCOL 1
#define HP_FIRMWARE "lpm-heater-1.0.0"
#define HP_MAX_LINE 40 /* longest host line taken, newline excluded */
#define HP_MAX_CHANNELS 8
#define HP_DUTY_MAX 1000 /* duty resolution: per mille */
#define HP_MAX_OUT 112   /* longest line we send, "*XX\n" included */

enum { HP_IDLE = 0, HP_RUN = 1, HP_TRIP = 2 };

#define HP_FAULT_WDT_RESET 0x01 /* the MCU's own watchdog reset it: the firmware hung */
#define HP_FAULT_BROWNOUT 0x02  /* reset by brown-out: the board's supply dipped */
#define HP_FAULT_RX_OVERRUN 0x04 /* received bytes were lost (where the port can tell) */

typedef void (*hp_write_fn)(void *ctx, const char *line, uint8_t len);
typedef void (*hp_duty_fn)(void *ctx, uint8_t channel, uint16_t duty);

typedef struct {
    hp_write_fn write;
    hp_duty_fn duty;
    void *ctx;
    uint8_t n_channels;
    uint16_t watchdog_ms;
    uint8_t faults;
    uint8_t state;
    uint32_t last_heartbeat_ms;
    uint16_t trips;
    uint16_t errors;
    uint16_t duties[HP_MAX_CHANNELS];
    char buf[HP_MAX_LINE];
    uint8_t len;
    uint8_t overflow;
} hp_state;

/* Every channel off, state IDLE, then the boot banner "V 0 …". */
void hp_init(hp_state *s, uint8_t n_channels, uint16_t watchdog_ms, uint8_t faults,
             hp_write_fn write, hp_duty_fn duty, void *ctx);
/* One received byte; a complete line is handled at once. */
void hp_feed(hp_state *s, uint8_t byte, uint32_t now_ms);
/* Call often (every loop): the watchdog. millis() may wrap; the arithmetic is modulo 2^32. */
void hp_tick(hp_state *s, uint32_t now_ms);
/* Set a sticky fault bit, reported in every status. */
void hp_set_fault(hp_state *s, uint8_t bit);
size_t hp_sizeof(void);

#ifdef __cplusplus
}
#endif
#endif
