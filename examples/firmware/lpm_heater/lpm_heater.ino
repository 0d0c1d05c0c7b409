// lpm_heater: the pouch rig's heater board, for an Arduino Uno or Nano (ATmega328P).
//
// Four channels, one logic-level N-MOSFET each (low-side switch of a string of four
// Peltier elements on the 3.7 V supply), driven by PWM on pins 3, 9, 10 and 11 (all at
// ≈ 490 Hz: Timers 1 and 2; pins 5 and 6 run Timer 0 at 980 Hz and are left alone).
// Duty 0 and 1000 are steady LOW and HIGH, so the paper's on/off schedule never switches
// at PWM rate. Wiring, protocol and safety: docs/real-rig.md.
//
// All the protocol lives in heater_proto.c (portable C, tested on the PC against the
// project's Python emulator); this file is only the board: pins, clock, serial, and the
// MCU's own watchdog, which resets the chip ≈ 0.5 s after this loop hangs (the gates go low
// with it and their pull-downs hold them there).
//
// Build: Arduino IDE (open this folder), or
//   arduino-cli compile --fqbn arduino:avr:uno examples/firmware/lpm_heater
//   arduino-cli upload -p /dev/ttyACM0 --fqbn arduino:avr:uno examples/firmware/lpm_heater
// or `make -C examples/firmware avr` with avr-gcc and Debian's arduino-core-avr.

#include <avr/interrupt.h>
#include <avr/wdt.h>

#include "heater_proto.h"

static const uint8_t PINS[] = {3, 9, 10, 11};
#define N_CHANNELS ((uint8_t)sizeof(PINS))
#define WATCHDOG_MS 1000  // heaters off this long after the last heartbeat
#define BAUD 115200

static hp_state proto;

// The reset cause, read before anything clears it. Optiboot (the Uno's bootloader) clears
// MCUSR itself and hands its value over in r2: take that when MCUSR reads 0.
uint8_t reset_cause __attribute__((section(".noinit")));
void read_reset_cause(void) __attribute__((naked, used, section(".init3")));
void read_reset_cause(void) {
  __asm__ __volatile__("sts %0, r2" : "=m"(reset_cause));  // naked: no locals, r2 as is
  if (MCUSR) reset_cause = MCUSR;
  MCUSR = 0;
  wdt_disable();  // a watchdog reset leaves it running: off until setup() arms it again
}

// Optiboot itself leaves through a watchdog reset, so WDRF alone does not mean the sketch
// hung. The watchdog runs in interrupt-then-reset mode: its first timeout marks the hang in
// RAM that survives the reset, its second resets the chip.
#define HANG_MAGIC 0xB7
uint8_t hang_marker __attribute__((section(".noinit")));
ISR(WDT_vect) { hang_marker = HANG_MAGIC; }

static void write_line(void *, const char *line, uint8_t len) {
  Serial.write((const uint8_t *)line, len);
}

static void set_duty(void *, uint8_t ch, uint16_t duty) {
  // 0 … 1000 → 0 … 255, rounded; analogWrite(pin, 0) and (pin, 255) hold the pin steady.
  uint8_t pwm = (uint8_t)(((uint32_t)duty * 255u + HP_DUTY_MAX / 2) / HP_DUTY_MAX);
  analogWrite(PINS[ch], pwm);
}

void setup() {
  for (uint8_t i = 0; i < N_CHANNELS; i++) {
    digitalWrite(PINS[i], LOW);  // low before it becomes an output: no glitch at boot
    pinMode(PINS[i], OUTPUT);
  }
  Serial.begin(BAUD);
  uint8_t faults = 0;
  if ((reset_cause & _BV(WDRF)) && hang_marker == HANG_MAGIC) faults |= HP_FAULT_WDT_RESET;
  if (reset_cause & _BV(BORF)) faults |= HP_FAULT_BROWNOUT;
  hang_marker = 0;
  hp_init(&proto, N_CHANNELS, WATCHDOG_MS, faults, write_line, set_duty, 0);
  wdt_enable(WDTO_250MS);
  WDTCSR |= _BV(WDIE);  // 250 ms without wdt_reset(): the ISR; 250 ms more: reset
}

void loop() {
  wdt_reset();
  int n = Serial.available();
  uint32_t now = millis();
  while (n-- > 0) hp_feed(&proto, (uint8_t)Serial.read(), now);
  hp_tick(&proto, millis());
}
