/* The heater line protocol, version 1: parser, state machine and watchdog (see heater_proto.h).
 *
 * Safety rules, in the order they are enforced:
 * - a line is taken only whole, printable and with a good checksum: noise never sets a duty;
 * - a duty is taken only while heartbeats arrive (state RUN);
 * - watchdog_ms after the last heartbeat every channel goes off by itself (state TRIP),
 *   and stays off until the host sends a heartbeat and its duties again.
 * rt_estimator/rig/heater_device.py mirrors this file statement for statement: change both.
 */
#include "heater_proto.h"

static const char *const STATE_NAMES[] = {"IDLE", "RUN", "TRIP"};

/* ---- output: a line is built in a buffer, then checksummed and written at once ---------- */

typedef struct {
    char text[HP_MAX_OUT];
    uint8_t len;
} out_line;

static void put_str(out_line *o, const char *str) {
    while (*str && o->len < HP_MAX_OUT - 4) o->text[o->len++] = *str++;
}

static void put_uint(out_line *o, uint32_t v) {
    char digits[10];
    uint8_t n = 0;
    do {
        digits[n++] = (char)('0' + v % 10);
        v /= 10;
    } while (v);
    while (n && o->len < HP_MAX_OUT - 4) o->text[o->len++] = digits[--n];
}

static const char HEX[] = "0123456789ABCDEF";

static void put_hex2(out_line *o, uint8_t v) {
    if (o->len < HP_MAX_OUT - 5) {
        o->text[o->len++] = HEX[v >> 4];
        o->text[o->len++] = HEX[v & 15];
    }
}

static void send(hp_state *s, out_line *o) {
    uint8_t x = 0, i;
    for (i = 0; i < o->len; i++) x ^= (uint8_t)o->text[i];
    o->text[o->len++] = '*';
    o->text[o->len++] = HEX[x >> 4];
    o->text[o->len++] = HEX[x & 15];
    o->text[o->len++] = '\n';
    s->write(s->ctx, o->text, o->len);
}

static void begin(out_line *o, char kind, int32_t seq) {
    o->len = 0;
    o->text[o->len++] = kind;
    o->text[o->len++] = ' ';
    if (seq < 0)
        o->text[o->len++] = '-';
    else
        put_uint(o, (uint32_t)seq);
}

static void send_version(hp_state *s, int32_t seq) {
    out_line o;
    begin(&o, 'V', seq);
    put_str(&o, " ");
    put_uint(&o, HP_PROTOCOL);
    put_str(&o, " " HP_FIRMWARE " ");
    put_uint(&o, s->n_channels);
    put_str(&o, " ");
    put_uint(&o, s->watchdog_ms);
    put_str(&o, " ");
    put_uint(&o, HP_DUTY_MAX);
    send(s, &o);
}

static void send_status(hp_state *s, int32_t seq) {
    out_line o;
    uint8_t i;
    begin(&o, 'S', seq);
    put_str(&o, " ");
    put_str(&o, STATE_NAMES[s->state]);
    put_str(&o, " ");
    put_hex2(&o, s->faults);
    put_str(&o, " ");
    put_uint(&o, s->trips);
    put_str(&o, " ");
    put_uint(&o, s->errors);
    for (i = 0; i < s->n_channels; i++) {
        put_str(&o, " ");
        put_uint(&o, s->duties[i]);
    }
    send(s, &o);
}

static void send_error(hp_state *s, int32_t seq, const char *code) {
    out_line o;
    s->errors++;
    begin(&o, 'E', seq);
    put_str(&o, " ");
    put_str(&o, code);
    send(s, &o);
}

static void send_ack(hp_state *s, int32_t seq, uint8_t ch, uint16_t duty) {
    out_line o;
    begin(&o, 'A', seq);
    put_str(&o, " ");
    put_uint(&o, ch);
    put_str(&o, " ");
    put_uint(&o, duty);
    send(s, &o);
}

/* ---- the heaters ------------------------------------------------------------------------- */

static void all_off(hp_state *s) {
    uint8_t i;
    for (i = 0; i < s->n_channels; i++) {
        s->duties[i] = 0;
        s->duty(s->ctx, i, 0);
    }
}

void hp_init(hp_state *s, uint8_t n_channels, uint16_t watchdog_ms, uint8_t faults,
             hp_write_fn write, hp_duty_fn duty, void *ctx) {
    s->write = write;
    s->duty = duty;
    s->ctx = ctx;
    s->n_channels = n_channels > HP_MAX_CHANNELS ? HP_MAX_CHANNELS : n_channels;
    s->watchdog_ms = watchdog_ms;
    s->faults = faults;
    s->state = HP_IDLE;
    s->last_heartbeat_ms = 0;
    s->trips = 0;
    s->errors = 0;
    s->len = 0;
    s->overflow = 0;
    all_off(s);
    send_version(s, 0);
}

void hp_tick(hp_state *s, uint32_t now_ms) {
    if (s->state == HP_RUN && (uint32_t)(now_ms - s->last_heartbeat_ms) >= s->watchdog_ms) {
        all_off(s);
        s->state = HP_TRIP;
        s->trips++;
        send_status(s, 0);
    }
}

void hp_set_fault(hp_state *s, uint8_t bit) { s->faults |= bit; }

size_t hp_sizeof(void) { return sizeof(hp_state); }

/* ---- the parser -------------------------------------------------------------------------- */

/* A decimal of 1-5 digits, at most max; 1 if it is one. */
static uint8_t parse_uint(const char *p, uint8_t n, uint16_t max, uint16_t *out) {
    uint32_t v = 0;
    uint8_t i;
    if (n < 1 || n > 5) return 0;
    for (i = 0; i < n; i++) {
        if (p[i] < '0' || p[i] > '9') return 0;
        v = v * 10 + (uint32_t)(p[i] - '0');
    }
    if (v > max) return 0;
    *out = (uint16_t)v;
    return 1;
}

static int8_t hex_digit(char c) {
    if (c >= '0' && c <= '9') return (int8_t)(c - '0');
    if (c >= 'A' && c <= 'F') return (int8_t)(c - 'A' + 10);
    if (c >= 'a' && c <= 'f') return (int8_t)(c - 'a' + 10);
    return -1;
}

#define MAX_TOKENS 5

static void handle_line(hp_state *s, uint32_t now_ms) {
    const char *b = s->buf;
    uint8_t n = s->len, body, i, x = 0, ntok = 0, start = 0;
    uint8_t tok_at[MAX_TOKENS], tok_len[MAX_TOKENS];
    int8_t hi, lo;
    uint16_t seq16 = 0, ch = 0, duty = 0;
    int32_t seq = -1;
    char cmd;

    for (i = 0; i < n; i++) {
        if ((uint8_t)b[i] < 0x20 || (uint8_t)b[i] > 0x7E) {
            send_error(s, -1, "CHAR");
            return;
        }
    }
    if (n < 4 || b[n - 3] != '*') {
        send_error(s, -1, "CRC");
        return;
    }
    hi = hex_digit(b[n - 2]);
    lo = hex_digit(b[n - 1]);
    body = (uint8_t)(n - 3);
    for (i = 0; i < body; i++) x ^= (uint8_t)b[i];
    if (hi < 0 || lo < 0 || x != (uint8_t)((hi << 4) | lo)) {
        send_error(s, -1, "CRC");
        return;
    }
    for (i = 0; i <= body; i++) {
        if (i == body || b[i] == ' ') {
            if (ntok < MAX_TOKENS) {
                tok_at[ntok] = start;
                tok_len[ntok] = (uint8_t)(i - start);
            }
            ntok++;
            start = (uint8_t)(i + 1);
        }
    }
    if (ntok >= 2 && parse_uint(b + tok_at[1], tok_len[1], 65535, &seq16)) seq = seq16;
    cmd = b[0];
    if (tok_len[0] != 1 || (cmd != 'I' && cmd != 'H' && cmd != 'D' && cmd != 'O')) {
        send_error(s, seq, "CMD");
        return;
    }
    if (seq < 0 || ntok != (cmd == 'D' ? 4 : 2)) {
        send_error(s, seq, "ARG");
        return;
    }
    switch (cmd) {
    case 'I':
        send_version(s, seq);
        return;
    case 'H':
        s->last_heartbeat_ms = now_ms;
        s->state = HP_RUN;
        send_status(s, seq);
        return;
    case 'O':
        all_off(s);
        send_status(s, seq);
        return;
    default: /* 'D' */
        if (!parse_uint(b + tok_at[2], tok_len[2], 255, &ch)) {
            send_error(s, seq, "ARG");
            return;
        }
        if (ch >= s->n_channels) {
            send_error(s, seq, "CH");
            return;
        }
        if (!parse_uint(b + tok_at[3], tok_len[3], HP_DUTY_MAX, &duty)) {
            send_error(s, seq, "ARG");
            return;
        }
        if (s->state != HP_RUN) {
            send_error(s, seq, "WD");
            return;
        }
        s->duties[ch] = duty;
        s->duty(s->ctx, (uint8_t)ch, duty);
        send_ack(s, seq, (uint8_t)ch, duty);
        return;
    }
}

void hp_feed(hp_state *s, uint8_t byte, uint32_t now_ms) {
    if (byte == '\r') return;
    if (byte == '\n') {
        if (s->overflow)
            send_error(s, -1, "LONG");
        else if (s->len)
            handle_line(s, now_ms);
        s->len = 0;
        s->overflow = 0;
        return;
    }
    if (s->overflow) return;
    if (s->len == HP_MAX_LINE) {
        s->overflow = 1;
        return;
    }
    s->buf[s->len++] = (char)byte;
}
