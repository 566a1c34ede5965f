#include "i2c.h"

#include <Wire.h>

#include "softtwin/config.h"

namespace softtwin {
namespace i2c {

namespace {
Status from_wire(uint8_t r) {
  switch (r) {
    case 0: return OK;
    case 2:
    case 3: return NACK;
    case 5: return TIMEOUT;
    default: return ERROR;
  }
}
}  // namespace

void begin() {
  Wire.begin();
  Wire.setClock(config::I2C_CLOCK_HZ);
  // Reset the TWI hardware on a timeout so the next transaction starts from a clean state.
  Wire.setWireTimeout(config::I2C_TIMEOUT_US, true);
}

Status write(uint8_t addr, uint8_t reg, const uint8_t* data, uint8_t n) {
  Wire.beginTransmission(addr);
  Wire.write(reg);
  for (uint8_t i = 0; i < n; ++i) Wire.write(data[i]);
  return from_wire(Wire.endTransmission());
}

Status write8(uint8_t addr, uint8_t reg, uint8_t value) { return write(addr, reg, &value, 1); }

Status read(uint8_t addr, uint8_t reg, uint8_t* dst, uint8_t n) {
  Status s = write(addr, reg, nullptr, 0);
  if (s != OK) return s;
  Wire.clearWireTimeoutFlag();
  uint8_t got = Wire.requestFrom(addr, n);
  if (got != n) {
    bool timed_out = Wire.getWireTimeoutFlag();
    Wire.clearWireTimeoutFlag();
    while (Wire.available()) Wire.read();
    return timed_out ? TIMEOUT : NACK;
  }
  for (uint8_t i = 0; i < n; ++i) dst[i] = static_cast<uint8_t>(Wire.read());
  return OK;
}

}  // namespace i2c
}  // namespace softtwin
