# softtwin firmware.
#   make -C firmware test   host build of the core + GoogleTest suite (build/), runs ctest
#   make -C firmware avr    ATmega2560 build (build-avr/softtwin.elf/.hex), size check
#   make -C firmware sim    simavr harness (build-sim/softtwin_sim): UART0 <-> a pty
#   make -C firmware clean
# Non-interactive, from a clean clone. Parallelism stays low on purpose (shared CI cores).
SHELL := /bin/bash
JOBS ?= 2

.PHONY: all test host avr sim size clean
all: test avr

# ------------------------------------------------------------------ host tests
BUILD := build
test: host
	cd $(BUILD) && ctest --output-on-failure

host:
	cmake -S . -B $(BUILD) -DCMAKE_BUILD_TYPE=RelWithDebInfo
	cmake --build $(BUILD) -j $(JOBS)

# ------------------------------------------------------------------ AVR build
ARDUINO_AVR ?= /usr/share/arduino/hardware/arduino/avr
CORE_DIR := $(ARDUINO_AVR)/cores/arduino
VARIANT_DIR := $(ARDUINO_AVR)/variants/mega
WIRE_DIR := $(ARDUINO_AVR)/libraries/Wire/src
AVR_BUILD := build-avr
MCU := atmega2560
F_CPU := 16000000L
FLASH_BYTES := 262144
RAM_BYTES := 8192
FLASH_MAX_PCT := 75
RAM_MAX_PCT := 60

AVR_CC := avr-gcc
AVR_CXX := avr-g++
AVR_OBJCOPY := avr-objcopy
AVR_SIZE := avr-size

# Serial buffers: 256 bytes of TX so a 50 Hz telemetry burst never blocks the loop.
AVR_DEFS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10819 -DARDUINO_AVR_MEGA2560 \
  -DARDUINO_ARCH_AVR -DSERIAL_TX_BUFFER_SIZE=256 -DSERIAL_RX_BUFFER_SIZE=128 \
  -DDECIMAL_DIG=__DECIMAL_DIG__
AVR_INC := -I$(CORE_DIR) -I$(VARIANT_DIR) -I$(WIRE_DIR) -I$(WIRE_DIR)/utility -Iinclude
AVR_OPT := -Os -g -ffunction-sections -fdata-sections -flto -MMD -MP
AVR_CFLAGS := $(AVR_DEFS) $(AVR_INC) $(AVR_OPT) -std=gnu11 -w
AVR_CXXFLAGS_CORE := $(AVR_DEFS) $(AVR_INC) $(AVR_OPT) -std=gnu++11 -fpermissive \
  -fno-exceptions -fno-threadsafe-statics -fno-rtti -w
AVR_CXXFLAGS := $(AVR_DEFS) $(AVR_INC) $(AVR_OPT) -std=gnu++14 -fno-exceptions \
  -fno-threadsafe-statics -fno-rtti -Wall -Wextra
AVR_LDFLAGS := -mmcu=$(MCU) -Os -flto -fuse-linker-plugin -Wl,--gc-sections

CORE_SRC := $(wildcard $(CORE_DIR)/*.c $(CORE_DIR)/*.cpp $(CORE_DIR)/*.S) \
  $(WIRE_DIR)/Wire.cpp $(WIRE_DIR)/utility/twi.c
APP_SRC := $(wildcard src/core/*.cpp src/avr/*.cpp)
CORE_OBJ := $(patsubst $(ARDUINO_AVR)/%,$(AVR_BUILD)/arduino/%.o,$(CORE_SRC))
APP_OBJ := $(patsubst %,$(AVR_BUILD)/app/%.o,$(APP_SRC))
ELF := $(AVR_BUILD)/softtwin.elf
HEX := $(AVR_BUILD)/softtwin.hex

avr: $(HEX) size

$(AVR_BUILD)/arduino/%.c.o: $(ARDUINO_AVR)/%.c
	@mkdir -p $(dir $@)
	$(AVR_CC) $(AVR_CFLAGS) -c $< -o $@
$(AVR_BUILD)/arduino/%.cpp.o: $(ARDUINO_AVR)/%.cpp
	@mkdir -p $(dir $@)
	$(AVR_CXX) $(AVR_CXXFLAGS_CORE) -c $< -o $@
$(AVR_BUILD)/arduino/%.S.o: $(ARDUINO_AVR)/%.S
	@mkdir -p $(dir $@)
	$(AVR_CC) $(AVR_DEFS) $(AVR_INC) -x assembler-with-cpp -flto -MMD -MP -c $< -o $@
$(AVR_BUILD)/app/%.cpp.o: %.cpp
	@mkdir -p $(dir $@)
	$(AVR_CXX) $(AVR_CXXFLAGS) -c $< -o $@

$(AVR_BUILD)/core.a: $(CORE_OBJ)
	rm -f $@
	avr-gcc-ar rcs $@ $^

$(ELF): $(APP_OBJ) $(AVR_BUILD)/core.a
	$(AVR_CXX) $(AVR_LDFLAGS) -o $@ $(APP_OBJ) $(AVR_BUILD)/core.a -lm

$(HEX): $(ELF)
	$(AVR_OBJCOPY) -O ihex -R .eeprom $< $@

# Flash = .text + .data (initialisers live in flash), static RAM = .data + .bss (+ .noinit).
size: $(ELF)
	@$(AVR_SIZE) -A $(ELF) | awk -v fmax=$(FLASH_BYTES) -v rmax=$(RAM_BYTES) \
	  -v fpct=$(FLASH_MAX_PCT) -v rpct=$(RAM_MAX_PCT) ' \
	  $$1==".text"{t=$$2} $$1==".data"{d=$$2} $$1==".bss"{b=$$2} $$1==".noinit"{n=$$2} \
	  END { f=t+d; r=d+b+n; \
	    printf "softtwin.elf (ATmega2560): flash %d bytes = %.1f %% of %d (limit %d %%), static RAM %d bytes = %.1f %% of %d (limit %d %%; data %d, bss %d, noinit %d)\n", \
	      f, 100*f/fmax, fmax, fpct, r, 100*r/rmax, rmax, rpct, d, b, n; \
	    if (100*f > fpct*fmax) { print "FAIL: flash use above the limit"; exit 1 } \
	    if (100*r > rpct*rmax) { print "FAIL: static RAM use above the limit"; exit 1 } }'

-include $(CORE_OBJ:.o=.d) $(APP_OBJ:.o=.d)

# ------------------------------------------------------------------ simavr harness
SIM_BUILD := build-sim
SIM := $(SIM_BUILD)/softtwin_sim
SIM_CFLAGS := -O2 -g -Wall -Wextra -std=gnu11 $(shell pkg-config --cflags simavr 2>/dev/null || echo -I/usr/include/simavr)
SIM_LIBS := $(shell pkg-config --libs simavr 2>/dev/null || echo -lsimavr) -lutil

sim: $(SIM)

$(SIM): sim/softtwin_sim.c
	@mkdir -p $(SIM_BUILD)
	cc $(SIM_CFLAGS) -o $@ $< $(SIM_LIBS)

clean:
	rm -rf $(BUILD) $(AVR_BUILD) $(SIM_BUILD)
