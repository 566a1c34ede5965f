#include "bno055.h"

#include "i2c.h"
#include "softtwin/config.h"
#include "softtwin/imu_math.h"

namespace softtwin {

namespace {
enum : uint8_t {
  CHIP_ID = 0x00,
  PAGE_ID = 0x07,
  EUL_HEADING_LSB = 0x1A,  // heading, roll, pitch: 3 x int16 LE, 1/16 degree
  CALIB_STAT = 0x35,
  UNIT_SEL = 0x3B,
  OPR_MODE = 0x3D,
  PWR_MODE = 0x3E,
  SYS_TRIGGER = 0x3F,
};
const uint8_t BNO055_ID = 0xA0;
const uint8_t MODE_CONFIG = 0x00;
const uint8_t MODE_NDOF = 0x0C;
const uint8_t TO_CONFIG_MS = 25;   // datasheet: 19 ms from any mode to CONFIG
const uint8_t TO_FUSION_MS = 10;   // datasheet: 7 ms from CONFIG to any mode
const uint8_t MAX_ERRORS = 3;      // consecutive failed reads before re-initialising

bool due(uint32_t now, uint32_t at) { return static_cast<int32_t>(now - at) >= 0; }
}  // namespace

void Bno055::begin(uint8_t address, uint32_t boot_done_ms) {
  addr_ = address;
  state_ = WAIT_BOOT;
  errors_ = 0;
  next_ms_ = boot_done_ms;
}

void Bno055::fail(uint32_t now) {
  state_ = WAIT_BOOT;  // probe again later
  next_ms_ = now + config::SENSOR_RETRY_MS;
}

void Bno055::service(uint32_t now) {
  if (state_ == RUNNING || !due(now, next_ms_)) return;
  switch (state_) {
    case WAIT_BOOT:
      state_ = PROBE;
      // fall through
    case PROBE: {
      uint8_t id = 0;
      if (i2c::read(addr_, CHIP_ID, &id, 1) != i2c::OK || id != BNO055_ID ||
          i2c::write8(addr_, PAGE_ID, 0) != i2c::OK ||
          i2c::write8(addr_, OPR_MODE, MODE_CONFIG) != i2c::OK) {
        fail(now);
        return;
      }
      state_ = CONFIGURE;
      next_ms_ = now + TO_CONFIG_MS;
      return;
    }
    case CONFIGURE:
      // Normal power, degrees, Windows orientation (UNIT_SEL = 0), internal oscillator.
      if (i2c::write8(addr_, PWR_MODE, 0x00) != i2c::OK ||
          i2c::write8(addr_, UNIT_SEL, 0x00) != i2c::OK ||
          i2c::write8(addr_, SYS_TRIGGER, 0x00) != i2c::OK ||
          i2c::write8(addr_, OPR_MODE, MODE_NDOF) != i2c::OK) {
        fail(now);
        return;
      }
      state_ = START_FUSION;
      next_ms_ = now + TO_FUSION_MS;
      return;
    case START_FUSION:
      state_ = RUNNING;
      errors_ = 0;
      return;
    default:
      return;
  }
}

void Bno055::read(uint32_t now, ImuSample& out) {
  out = ImuSample{now, 0, 0, 0, IMU_NO_SENSOR};
  if (state_ != RUNNING) return;
  uint8_t b[6];
  uint8_t calib = 0;
  i2c::Status s = i2c::read(addr_, EUL_HEADING_LSB, b, 6);
  if (s == i2c::OK) s = i2c::read(addr_, CALIB_STAT, &calib, 1);
  if (s != i2c::OK) {
    out.status = s == i2c::TIMEOUT ? IMU_TIMEOUT : IMU_NO_SENSOR;
    if (++errors_ >= MAX_ERRORS) fail(now);
    return;
  }
  errors_ = 0;
  int16_t roll_bno = static_cast<int16_t>(b[2] | b[3] << 8);
  int16_t pitch_bno = static_cast<int16_t>(b[4] | b[5] << 8);
  bno055_euler_to_roll_pitch(roll_bno, pitch_bno, config::IMU_X_SIGN, config::IMU_Y_SIGN,
                             out.roll_cdeg, out.pitch_cdeg);
  out.calib = static_cast<uint8_t>(calib >> 6);
  out.status = IMU_OK;
}

}  // namespace softtwin
