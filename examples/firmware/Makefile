# Build the heater firmware's pieces without the Arduino IDE.
#   make host    the protocol core on a PC behind a pty (build/heater_host), for the tests
#   make lib     the core as a shared library (build/libheater_proto.so), for ctypes
#   make avr     the whole sketch for an Uno (build/lpm_heater.hex), with avr-gcc and
#                Debian's arduino-core-avr; flash it with
#                avrdude -p m328p -c arduino -P /dev/ttyACM0 -b 115200 -U flash:w:build/lpm_heater.hex
CC      ?= cc
BUILD   ?= build
SKETCH  := lpm_heater
CFLAGS  ?= -O2 -std=c99 -Wall -Wextra -Werror
ARDUINO ?= /usr/share/arduino/hardware/arduino/avr
CORE    := $(ARDUINO)/cores/arduino
VARIANT := $(ARDUINO)/variants/standard
MCU     := atmega328p
AVRFLAGS := -mmcu=$(MCU) -DF_CPU=16000000L -DARDUINO=10819 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR \
            -Os -ffunction-sections -fdata-sections -I$(CORE) -I$(VARIANT) -I$(SKETCH)

.PHONY: host lib avr clean

host: $(BUILD)/heater_host
lib: $(BUILD)/libheater_proto.so

$(BUILD)/heater_host: host/heater_host.c $(SKETCH)/heater_proto.c $(SKETCH)/heater_proto.h
	@mkdir -p $(BUILD)
	$(CC) $(filter-out -std=c99,$(CFLAGS)) -I$(SKETCH) -o $@ host/heater_host.c $(SKETCH)/heater_proto.c

$(BUILD)/libheater_proto.so: $(SKETCH)/heater_proto.c $(SKETCH)/heater_proto.h
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) -shared -fPIC -o $@ $(SKETCH)/heater_proto.c

avr: $(BUILD)/$(SKETCH).hex

$(BUILD)/avr/core.a: $(wildcard $(CORE)/*.c $(CORE)/*.cpp $(CORE)/*.S)
	@mkdir -p $(BUILD)/avr/core
	cd $(BUILD)/avr/core && for f in $(CORE)/*.c; do avr-gcc $(AVRFLAGS) -std=gnu11 -c $$f || exit 1; done
	cd $(BUILD)/avr/core && for f in $(CORE)/*.cpp; do avr-g++ $(AVRFLAGS) -std=gnu++11 -fno-exceptions -fno-threadsafe-statics -DDECIMAL_DIG=17 -c $$f || exit 1; done
	cd $(BUILD)/avr/core && for f in $(CORE)/*.S; do avr-gcc $(AVRFLAGS) -x assembler-with-cpp -c $$f || exit 1; done
	avr-ar rcs $@ $(BUILD)/avr/core/*.o

$(BUILD)/$(SKETCH).elf: $(SKETCH)/$(SKETCH).ino $(SKETCH)/heater_proto.c $(SKETCH)/heater_proto.h $(BUILD)/avr/core.a
	@mkdir -p $(BUILD)/avr
	{ echo '#include <Arduino.h>'; echo '#line 1 "$(SKETCH).ino"'; cat $(SKETCH)/$(SKETCH).ino; } > $(BUILD)/avr/$(SKETCH).cpp
	avr-g++ $(AVRFLAGS) -std=gnu++11 -fno-exceptions -Wall -Wextra -c -o $(BUILD)/avr/sketch.o $(BUILD)/avr/$(SKETCH).cpp
	avr-gcc $(AVRFLAGS) -std=gnu11 -Wall -Wextra -c -o $(BUILD)/avr/heater_proto.o $(SKETCH)/heater_proto.c
	avr-gcc -mmcu=$(MCU) -Os -Wl,--gc-sections -o $@ $(BUILD)/avr/sketch.o $(BUILD)/avr/heater_proto.o $(BUILD)/avr/core.a -lm
	avr-size $@

$(BUILD)/$(SKETCH).hex: $(BUILD)/$(SKETCH).elf
	avr-objcopy -O ihex -R .eeprom $< $@

clean:
	rm -rf $(BUILD)
