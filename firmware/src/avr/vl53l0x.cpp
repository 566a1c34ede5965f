#include "vl53l0x.h"

#include <Arduino.h>
#include <avr/pgmspace.h>
#include <avr/wdt.h>

#include "softtwin/config.h"
#include "softtwin/hal.h"

namespace softtwin {

namespace {

// Register addresses (ST API vl53l0x_device.h names).
enum : uint8_t {
  SYSRANGE_START = 0x00,
  SYSTEM_SEQUENCE_CONFIG = 0x01,
  SYSTEM_INTERMEASUREMENT_PERIOD = 0x04,
  SYSTEM_INTERRUPT_CONFIG_GPIO = 0x0A,
  SYSTEM_INTERRUPT_CLEAR = 0x0B,
  RESULT_INTERRUPT_STATUS = 0x13,
  RESULT_RANGE_STATUS = 0x14,
  FINAL_RANGE_CONFIG_MIN_COUNT_RATE_RTN_LIMIT = 0x44,
  DYNAMIC_SPAD_NUM_REQUESTED_REF_SPAD = 0x4E,
  DYNAMIC_SPAD_REF_EN_START_OFFSET = 0x4F,
  MSRC_CONFIG_CONTROL = 0x60,
  GPIO_HV_MUX_ACTIVE_HIGH = 0x84,
  VHV_CONFIG_PAD_SCL_SDA_EXTSUP_HV = 0x89,
  I2C_SLAVE_DEVICE_ADDRESS = 0x8A,
  GLOBAL_CONFIG_SPAD_ENABLES_REF_0 = 0xB0,
  GLOBAL_CONFIG_REF_EN_START_SELECT = 0xB6,
  IDENTIFICATION_MODEL_ID = 0xC0,
  OSC_CALIBRATE_VAL = 0xF8,
};

const uint8_t MODEL_ID = 0xEE;
const uint8_t RANGE_STATUS_VALID = 11;  // DeviceRangeStatus "range complete"

// DefaultTuningSettings of the ST API (vl53l0x_tuning.h), as (register, value) pairs; 0xFF
// selects the register page. Kept in flash.
const uint8_t kTuning[][2] PROGMEM = {
    {0xFF, 0x01}, {0x00, 0x00}, {0xFF, 0x00}, {0x09, 0x00}, {0x10, 0x00}, {0x11, 0x00},
    {0x24, 0x01}, {0x25, 0xFF}, {0x75, 0x00}, {0xFF, 0x01}, {0x4E, 0x2C}, {0x48, 0x00},
    {0x30, 0x20}, {0xFF, 0x00}, {0x30, 0x09}, {0x54, 0x00}, {0x31, 0x04}, {0x32, 0x03},
    {0x40, 0x83}, {0x46, 0x25}, {0x60, 0x00}, {0x27, 0x00}, {0x50, 0x06}, {0x51, 0x00},
    {0x52, 0x96}, {0x56, 0x08}, {0x57, 0x30}, {0x61, 0x00}, {0x62, 0x00}, {0x64, 0x00},
    {0x65, 0x00}, {0x66, 0xA0}, {0xFF, 0x01}, {0x22, 0x32}, {0x47, 0x14}, {0x49, 0xFF},
    {0x4A, 0x00}, {0xFF, 0x00}, {0x7A, 0x0A}, {0x7B, 0x00}, {0x78, 0x21}, {0xFF, 0x01},
    {0x23, 0x34}, {0x42, 0x00}, {0x44, 0xFF}, {0x45, 0x26}, {0x46, 0x05}, {0x40, 0x40},
    {0x0E, 0x06}, {0x20, 0x1A}, {0x43, 0x40}, {0xFF, 0x00}, {0x34, 0x03}, {0x35, 0x44},
    {0xFF, 0x01}, {0x31, 0x04}, {0x4B, 0x09}, {0x4C, 0x05}, {0x4D, 0x04}, {0xFF, 0x00},
    {0x44, 0x00}, {0x45, 0x20}, {0x47, 0x08}, {0x48, 0x28}, {0x67, 0x00}, {0x70, 0x04},
    {0x71, 0x01}, {0x72, 0xFE}, {0x76, 0x00}, {0x77, 0x00}, {0xFF, 0x01}, {0x0D, 0x01},
    {0xFF, 0x00}, {0x80, 0x01}, {0x01, 0xF8}, {0xFF, 0x01}, {0x8E, 0x01}, {0x00, 0x01},
    {0xFF, 0x00}, {0x80, 0x00},
};

}  // namespace

void Vl53l0x::w(uint8_t reg, uint8_t v) { wn(reg, &v, 1); }

void Vl53l0x::w16(uint8_t reg, uint16_t v) {
  uint8_t b[2] = {static_cast<uint8_t>(v >> 8), static_cast<uint8_t>(v)};
  wn(reg, b, 2);
}

void Vl53l0x::w32(uint8_t reg, uint32_t v) {
  uint8_t b[4] = {static_cast<uint8_t>(v >> 24), static_cast<uint8_t>(v >> 16),
                  static_cast<uint8_t>(v >> 8), static_cast<uint8_t>(v)};
  wn(reg, b, 4);
}

void Vl53l0x::wn(uint8_t reg, const uint8_t* src, uint8_t n) {
  if (failed_) return;
  i2c::Status s = i2c::write(addr_, reg, src, n);
  if (s != i2c::OK) {
    failed_ = true;
    error_ = s;
  }
}

void Vl53l0x::rn(uint8_t reg, uint8_t* dst, uint8_t n) {
  if (failed_) {
    for (uint8_t i = 0; i < n; ++i) dst[i] = 0;
    return;
  }
  i2c::Status s = i2c::read(addr_, reg, dst, n);
  if (s != i2c::OK) {
    failed_ = true;
    error_ = s;
    for (uint8_t i = 0; i < n; ++i) dst[i] = 0;
  }
}

uint8_t Vl53l0x::r(uint8_t reg) {
  uint8_t v = 0;
  rn(reg, &v, 1);
  return v;
}

// Polls until (reg & mask) is non-zero (until_set) or zero; bounded by TOF_IO_TIMEOUT_MS.
bool Vl53l0x::wait_for(uint8_t reg, uint8_t mask, bool until_set) {
  uint32_t t0 = millis();
  while (!failed_) {
    bool set = (r(reg) & mask) != 0;
    if (set == until_set) return !failed_;
    if (millis() - t0 > config::TOF_IO_TIMEOUT_MS) {
      failed_ = true;
      error_ = i2c::TIMEOUT;
    }
    wdt_reset();
  }
  return false;
}

bool Vl53l0x::model_id_ok() {
  uint8_t id = r(IDENTIFICATION_MODEL_ID);
  if (!failed_ && id != MODEL_ID) {
    failed_ = true;
    error_ = i2c::ERROR;  // something answers, but it is no VL53L0X
  }
  return !failed_;
}

bool Vl53l0x::begin(uint8_t address, uint16_t period_ms) {
  failed_ = false;
  error_ = i2c::OK;
  addr_ = config::TOF_DEFAULT_ADDRESS;
  if (!model_id_ok()) return false;
  w(I2C_SLAVE_DEVICE_ADDRESS, address & 0x7F);
  if (failed_) return false;
  addr_ = address;
  if (!model_id_ok() || !init_sequence()) return false;
  start_continuous(period_ms);
  return !failed_;
}

bool Vl53l0x::resume(uint8_t address, uint16_t period_ms) {
  failed_ = false;
  error_ = i2c::OK;
  addr_ = address;
  if (!model_id_ok()) return false;
  start_continuous(period_ms);
  return !failed_;
}

bool Vl53l0x::init_sequence() {
  // DataInit: 2V8 I/O, standard I2C mode, read the stop variable.
  w(VHV_CONFIG_PAD_SCL_SDA_EXTSUP_HV, r(VHV_CONFIG_PAD_SCL_SDA_EXTSUP_HV) | 0x01);
  w(0x88, 0x00);
  w(0x80, 0x01);
  w(0xFF, 0x01);
  w(0x00, 0x00);
  stop_variable_ = r(0x91);
  w(0x00, 0x01);
  w(0xFF, 0x00);
  w(0x80, 0x00);
  // Disable the MSRC and pre-range signal rate checks; final range limit 0.25 MCPS (Q9.7).
  w(MSRC_CONFIG_CONTROL, r(MSRC_CONFIG_CONTROL) | 0x12);
  w16(FINAL_RANGE_CONFIG_MIN_COUNT_RATE_RTN_LIMIT, 32);
  w(SYSTEM_SEQUENCE_CONFIG, 0xFF);

  // StaticInit: reference SPAD count and type from the NVM.
  w(0x80, 0x01);
  w(0xFF, 0x01);
  w(0x00, 0x00);
  w(0xFF, 0x06);
  w(0x83, r(0x83) | 0x04);
  w(0xFF, 0x07);
  w(0x81, 0x01);
  w(0x80, 0x01);
  w(0x94, 0x6B);
  w(0x83, 0x00);
  if (!wait_for(0x83, 0xFF, true)) return false;
  w(0x83, 0x01);
  uint8_t info = r(0x92);
  uint8_t spad_count = info & 0x7F;
  bool aperture = (info & 0x80) != 0;
  w(0x81, 0x00);
  w(0xFF, 0x06);
  w(0x83, r(0x83) & static_cast<uint8_t>(~0x04));
  w(0xFF, 0x01);
  w(0x00, 0x01);
  w(0xFF, 0x00);
  w(0x80, 0x00);

  // Enable exactly spad_count reference SPADs, starting at the first of the right type.
  uint8_t map[6];
  rn(GLOBAL_CONFIG_SPAD_ENABLES_REF_0, map, 6);
  w(0xFF, 0x01);
  w(DYNAMIC_SPAD_REF_EN_START_OFFSET, 0x00);
  w(DYNAMIC_SPAD_NUM_REQUESTED_REF_SPAD, 0x2C);
  w(0xFF, 0x00);
  w(GLOBAL_CONFIG_REF_EN_START_SELECT, 0xB4);
  uint8_t first = aperture ? 12 : 0, enabled = 0;
  for (uint8_t i = 0; i < 48; ++i) {
    uint8_t bit = static_cast<uint8_t>(1u << (i % 8));
    if (i < first || enabled == spad_count) {
      map[i / 8] &= static_cast<uint8_t>(~bit);
    } else if (map[i / 8] & bit) {
      ++enabled;
    }
  }
  wn(GLOBAL_CONFIG_SPAD_ENABLES_REF_0, map, 6);

  for (uint8_t i = 0; i < sizeof(kTuning) / sizeof(kTuning[0]) && !failed_; ++i) {
    w(pgm_read_byte(&kTuning[i][0]), pgm_read_byte(&kTuning[i][1]));
  }

  // New-sample-ready interrupt, active low; clear it.
  w(SYSTEM_INTERRUPT_CONFIG_GPIO, 0x04);
  w(GPIO_HV_MUX_ACTIVE_HIGH, r(GPIO_HV_MUX_ACTIVE_HIGH) & static_cast<uint8_t>(~0x10));
  w(SYSTEM_INTERRUPT_CLEAR, 0x01);
  w(SYSTEM_SEQUENCE_CONFIG, 0xE8);  // MSRC and TCC off

  // Reference calibration: VHV, then phase.
  w(SYSTEM_SEQUENCE_CONFIG, 0x01);
  if (!ref_calibration(0x40)) return false;
  w(SYSTEM_SEQUENCE_CONFIG, 0x02);
  if (!ref_calibration(0x00)) return false;
  w(SYSTEM_SEQUENCE_CONFIG, 0xE8);
  return !failed_;
}

bool Vl53l0x::ref_calibration(uint8_t vhv_init_byte) {
  w(SYSRANGE_START, static_cast<uint8_t>(0x01 | vhv_init_byte));
  if (!wait_for(RESULT_INTERRUPT_STATUS, 0x07, true)) return false;
  w(SYSTEM_INTERRUPT_CLEAR, 0x01);
  w(SYSRANGE_START, 0x00);
  return !failed_;
}

void Vl53l0x::start_continuous(uint16_t period_ms) {
  w(0x80, 0x01);
  w(0xFF, 0x01);
  w(0x00, 0x00);
  w(0x91, stop_variable_);
  w(0x00, 0x01);
  w(0xFF, 0x00);
  w(0x80, 0x00);
  uint8_t osc[2];
  rn(OSC_CALIBRATE_VAL, osc, 2);
  uint16_t cal = static_cast<uint16_t>(osc[0] << 8 | osc[1]);
  uint32_t period = period_ms;
  if (cal) period *= cal;  // the period register counts oscillator ticks
  w32(SYSTEM_INTERMEASUREMENT_PERIOD, period);
  w(SYSRANGE_START, 0x04);  // continuous timed mode
}

Vl53l0x::Result Vl53l0x::poll(uint16_t& mm, uint8_t& status) {
  failed_ = false;
  if ((r(RESULT_INTERRUPT_STATUS) & 0x07) == 0) return failed_ ? FAILED : NOT_READY;
  uint8_t b[12];
  rn(RESULT_RANGE_STATUS, b, 12);
  w(SYSTEM_INTERRUPT_CLEAR, 0x01);
  if (failed_) return FAILED;
  mm = static_cast<uint16_t>(b[10] << 8 | b[11]);
  uint8_t device_status = (b[0] >> 3) & 0x0F;
  if (mm >= 8190) {
    status = TOF_OUT_OF_RANGE;
  } else if (device_status != RANGE_STATUS_VALID) {
    status = TOF_SIGNAL;
  } else {
    status = TOF_OK;
  }
  if (status != TOF_OK) mm = 0;
  return SAMPLE;
}

}  // namespace softtwin
