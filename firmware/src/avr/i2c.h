// I2C register access over Arduino's Wire with its timeout enabled: a missing sensor or a
// stuck bus costs at most I2C_TIMEOUT_US per transaction, never a hang.
#ifndef SOFTTWIN_AVR_I2C_H
#define SOFTTWIN_AVR_I2C_H

#include <stdint.h>

namespace softtwin {
namespace i2c {

enum Status : uint8_t { OK = 0, NACK, TIMEOUT, ERROR };

void begin();
Status write(uint8_t addr, uint8_t reg, const uint8_t* data, uint8_t n);
Status write8(uint8_t addr, uint8_t reg, uint8_t value);
Status read(uint8_t addr, uint8_t reg, uint8_t* dst, uint8_t n);  // n <= 32 (Wire buffer)

}  // namespace i2c
}  // namespace softtwin

#endif
