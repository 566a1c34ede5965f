// softtwin firmware for the Arduino Mega 2560: wires the core (src/core) to the hardware.
#include <Arduino.h>
#include <avr/io.h>
#include <avr/wdt.h>

#include "avr_hal.h"
#include "softtwin/config.h"
#include "softtwin/controller.h"

using namespace softtwin;

// The reset cause must be read before anything clears it, and the AVR watchdog must be
// stopped early: after a watchdog reset it stays armed at its shortest period.
uint8_t g_mcusr __attribute__((section(".noinit")));
extern "C" void softtwin_save_reset_cause(void) __attribute__((naked, used, section(".init3")));
extern "C" void softtwin_save_reset_cause(void) {
  g_mcusr = MCUSR;
  MCUSR = 0;
  wdt_disable();
}

namespace {

AvrHal hal;
Controller controller(hal);

ResetCause reset_cause(uint8_t mcusr) {
  if (mcusr & _BV(PORF)) return ResetCause::POWER;
  if (mcusr & _BV(WDRF)) return ResetCause::WDT;
  if (mcusr & _BV(BORF)) return ResetCause::BOD;
  if (mcusr & _BV(EXTRF)) return ResetCause::EXT;
  return ResetCause::OTHER;  // e.g. a bootloader that cleared MCUSR
}

}  // namespace

void setup() {
  hal.begin_outputs();  // valves closed before anything else
  if (config::HW_WATCHDOG) wdt_enable(WDTO_1S);
  hal.begin_serial();
  controller.begin(reset_cause(g_mcusr));
  hal.begin_sensors();
}

void loop() {
  wdt_reset();
  controller.step();
  hal.service();
}
