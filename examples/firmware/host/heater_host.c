/* The firmware's protocol core on a PC, behind a pseudo-terminal: a board without the board.
 *
 *   cc -O2 -I ../lpm_heater -o heater_host heater_host.c ../lpm_heater/heater_proto.c
 *   ./heater_host --link /tmp/heater0 [--channels 4] [--watchdog-ms 1000]
 *
 * It creates a pty, points the symlink --link at it (as `socat pty,link=` would), and runs
 * heater_proto.c exactly as lpm_heater.ino does, with a millisecond clock. What the gate
 * pins would do goes to stdout, one line per change: "<ms> duty <channel> <duty>".
 * The project's tests run the bridge against it. SIGINT/SIGTERM remove the link and exit.
 */
#define _XOPEN_SOURCE 600
#define _DEFAULT_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "heater_proto.h"

static volatile sig_atomic_t stop;
static int master = -1;

static uint32_t now_ms(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint32_t)((uint64_t)ts.tv_sec * 1000u + (uint64_t)ts.tv_nsec / 1000000u);
}

static void write_line(void *ctx, const char *line, uint8_t len) {
    (void)ctx;
    while (len > 0) {
        ssize_t n = write(master, line, len);
        if (n < 0) {
            if (errno == EINTR) continue;
            return; /* nobody reads: the line is lost, as on a cut TX wire */
        }
        line += n;
        len = (uint8_t)(len - n);
    }
}

static void set_duty(void *ctx, uint8_t ch, uint16_t duty) {
    (void)ctx;
    printf("%lu duty %u %u\n", (unsigned long)now_ms(), ch, duty);
    fflush(stdout);
}

static void on_signal(int sig) {
    (void)sig;
    stop = 1;
}

int main(int argc, char **argv) {
    const char *link_path = NULL;
    int channels = 4, watchdog_ms = 1000, i, slave;
    hp_state s;
    struct termios tio;
    struct sigaction sa;

    for (i = 1; i + 1 < argc; i += 2) {
        if (!strcmp(argv[i], "--link")) link_path = argv[i + 1];
        else if (!strcmp(argv[i], "--channels")) channels = atoi(argv[i + 1]);
        else if (!strcmp(argv[i], "--watchdog-ms")) watchdog_ms = atoi(argv[i + 1]);
        else break;
    }
    if (!link_path || i < argc || channels < 1 || channels > HP_MAX_CHANNELS ||
        watchdog_ms < 1 || watchdog_ms > 65535) {
        fprintf(stderr, "usage: %s --link PATH [--channels 1-%d] [--watchdog-ms 1-65535]\n",
                argv[0], HP_MAX_CHANNELS);
        return 2;
    }
    master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) || unlockpt(master)) {
        perror("pty");
        return 1;
    }
    /* Hold the slave open, raw: the host may come and go without hanging the pty up. */
    slave = open(ptsname(master), O_RDWR | O_NOCTTY);
    if (slave < 0 || tcgetattr(slave, &tio)) {
        perror("pty slave");
        return 1;
    }
    cfmakeraw(&tio);
    tcsetattr(slave, TCSANOW, &tio);
    unlink(link_path);
    if (symlink(ptsname(master), link_path)) {
        perror(link_path);
        return 1;
    }
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);

    hp_init(&s, (uint8_t)channels, (uint16_t)watchdog_ms, 0, write_line, set_duty, NULL);
    printf("ready %s\n", link_path);
    fflush(stdout);
    while (!stop) {
        struct pollfd p = {master, POLLIN, 0};
        uint8_t buf[256];
        if (poll(&p, 1, 1) > 0 && (p.revents & POLLIN)) {
            ssize_t n = read(master, buf, sizeof buf);
            uint32_t t = now_ms();
            for (ssize_t k = 0; k < n; k++) hp_feed(&s, buf[k], t);
        }
        hp_tick(&s, now_ms());
    }
    unlink(link_path);
    close(slave);
    close(master);
    return 0;
}
