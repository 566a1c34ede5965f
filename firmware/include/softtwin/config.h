// softtwin firmware configuration: the ONE place for robot shape, limits, timing and pins.
//
// Everything the firmware announces in VER and enforces on its own is here. The core
// (src/core, built on the host and on the AVR) reads the shape, limits and timing; only the
// Arduino drivers (src/avr) read the pin map and the I2C addresses.
//
// Shared by avr-g++ 5.4 (C++14 without a standard library) and the host compiler: plain
// constexpr values, no <cstdint>, no std containers.
#ifndef SOFTTWIN_CONFIG_H
#define SOFTTWIN_CONFIG_H

#include <stdint.h>

namespace softtwin {
namespace config {

// ---------------------------------------------------------------- robot shape (PETER)
constexpr uint8_t MODULES = 2;                       // numbered 1..MODULES on the wire
constexpr uint8_t ACTUATORS[MODULES] = {3, 3};       // per module, numbered 0..n-1 on the wire
constexpr uint8_t MAX_MODULES = 8;                   // fixed buffer sizes below
constexpr uint8_t MAX_ACTUATORS = 24;

constexpr uint8_t actuators_before(uint8_t module_index) {
  return module_index == 0 ? 0 : static_cast<uint8_t>(ACTUATORS[module_index - 1] +
                                                     actuators_before(module_index - 1));
}
constexpr uint8_t TOTAL_ACTUATORS = actuators_before(MODULES);  // 6 on PETER
static_assert(MODULES >= 1 && MODULES <= MAX_MODULES, "module count");
static_assert(TOTAL_ACTUATORS <= MAX_ACTUATORS, "actuator count");

// ---------------------------------------------------------------- protocol and limits
constexpr const char* FW_VERSION = "1.0.0";
constexpr uint8_t PROTO_VERSION = 1;
constexpr uint16_t PULSE_MAX_MS = 2000;   // longer INF/VNT are refused (RANGE), never clipped
constexpr uint16_t FILL_MAX_MS = 6000;    // cumulative inflation per actuator (LIMIT)
constexpr uint16_t WATCHDOG_MS = 300;     // host silence -> every valve closed
// Venting is VENT_RATIO = 3.5 times slower than filling: a fill is kept in 1/7 ms units so
// that 1 ms of inflation adds 7 and 1 ms of venting removes 2 (7 / 2 = 3.5), exactly.
constexpr uint8_t FILL_UNITS_PER_INFLATE_MS = 7;
constexpr uint8_t FILL_UNITS_PER_VENT_MS = 2;
constexpr uint8_t RATE_DEFAULT_HZ = 50;   // STA and IMU frames
constexpr uint8_t RATE_MIN_HZ = 1;
constexpr uint8_t RATE_MAX_HZ = 100;
static_assert(static_cast<uint32_t>(FILL_MAX_MS) * FILL_UNITS_PER_INFLATE_MS <= 0xFFFFu,
              "fill units must fit in 16 bits");

// ---------------------------------------------------------------- serial link
constexpr uint32_t BAUD = 115200;
constexpr uint8_t LINE_MAX_BYTES = 255;   // including CR and LF
constexpr uint8_t FIELD_MAX_CHARS = 160;
constexpr uint8_t MAX_FIELDS = 8;         // more are parsed (grammar) but not stored
constexpr uint8_t RX_BYTES_PER_STEP = 128;  // bounded work per loop iteration
// Telemetry is only queued when this much TX room stays free afterwards, so that an ACK,
// NAK or VER (the longest answer is about 50 bytes) always fits behind it.
constexpr uint8_t TX_ANSWER_RESERVE = 56;

// ---------------------------------------------------------------- sensors
constexpr uint16_t TOF_PERIOD_MS = 140;        // VL53L0X continuous timed mode, about 7 Hz
constexpr uint16_t TOF_STALE_MS = 3 * TOF_PERIOD_MS;  // no sample for this long -> TIMEOUT
constexpr uint16_t SENSOR_RETRY_MS = 2000;     // re-probe a missing sensor this often
constexpr uint16_t I2C_TIMEOUT_US = 3000;      // per Wire transaction (bus stuck, no sensor)
constexpr uint32_t I2C_CLOCK_HZ = 400000;
constexpr uint16_t TOF_IO_TIMEOUT_MS = 50;     // VL53L0X init polling loops
constexpr uint16_t IMU_BOOT_MS = 700;          // BNO055 power-on/reset to I2C ready (650 typ.)
// BNO055 Euler output (Windows format, right-hand rule, intrinsic Z-Y-X): "pitch" is about
// the sensor x axis (+-180 deg), "roll" about y (+-90 deg). The signs below let a module
// whose IMU is mounted rotated by 180 deg about z be corrected without code changes.
constexpr int8_t IMU_X_SIGN = 1;   // multiplies the BNO055 pitch (about x)
constexpr int8_t IMU_Y_SIGN = 1;   // multiplies the BNO055 roll (about y)

// ---------------------------------------------------------------- Arduino Mega 2560 pin map
//
//  function                       pins                     notes
//  serial to host (USART0)        0 RX, 1 TX               USB, 115200 8N1
//  emergency-stop input           2                        INPUT_PULLUP, active low: a
//                                                          normally-open contact to GND.
//                                                          (A cut wire reads as released: the
//                                                          e-stop must also cut valve power.)
//  I2C (TWI)                      20 SDA, 21 SCL           400 kHz, all TOF + IMU on one bus
//  inflate valve (3/2), M1 A0..2  22, 24, 26               HIGH = open (through a driver)
//  vent valve (2/2),    M1 A0..2  23, 25, 27
//  inflate valve,       M2 A0..2  28, 30, 32
//  vent valve,          M2 A0..2  29, 31, 33
//  VL53L0X XSHUT, M1 / M2         40, 41                   LOW = sensor off (address reset)
//  BNO055 nRESET (both IMUs)      42                       held LOW while the TOFs get their
//                                                          addresses (see below)
//  status LED                     13                       on while any fault is set
//
// All valve outputs are driven LOW before anything else at boot (valves closed). A module m
// (1-based) actuator a uses inflate pin 22 + 2*(3*(m-1)+a) and the vent pin right after it.
//
// I2C addresses: every VL53L0X powers up at 0x29, which is also the second BNO055's address.
// So at boot both BNO055 are held in reset, the TOFs are released one at a time (XSHUT) and
// moved to TOF_ADDRESS[i]; then the IMUs are released and answer at IMU_ADDRESS[i].
constexpr uint8_t VALVE_INFLATE_PIN[TOTAL_ACTUATORS] = {22, 24, 26, 28, 30, 32};
constexpr uint8_t VALVE_VENT_PIN[TOTAL_ACTUATORS] = {23, 25, 27, 29, 31, 33};
constexpr uint8_t ESTOP_PIN = 2;
constexpr uint8_t LED_PIN = 13;
constexpr uint8_t TOF_XSHUT_PIN[MODULES] = {40, 41};
constexpr uint8_t IMU_RESET_PIN = 42;
constexpr uint8_t TOF_DEFAULT_ADDRESS = 0x29;
constexpr uint8_t TOF_ADDRESS[MODULES] = {0x30, 0x31};
constexpr uint8_t IMU_ADDRESS[MODULES] = {0x28, 0x29};  // BNO055 ADR pin low / high

// Hardware (AVR) watchdog: resets a hung loop. Sensor init feeds it, so keep it above the
// longest blocking step (a VL53L0X init, < 300 ms with every poll timing out). Old Mega
// bootloaders (stk500v2 before 2012) hang after a watchdog reset: set false on such boards.
constexpr bool HW_WATCHDOG = true;

}  // namespace config
}  // namespace softtwin

#endif  // SOFTTWIN_CONFIG_H
