// CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final XOR).
#ifndef SOFTTWIN_CRC16_H
#define SOFTTWIN_CRC16_H

#include <stddef.h>
#include <stdint.h>

namespace softtwin {

constexpr uint16_t CRC16_INIT = 0xFFFF;

// One byte at a time without a table: 512 bytes of flash saved on the AVR for ~20 cycles a byte.
inline uint16_t crc16_update(uint16_t crc, uint8_t byte) {
  uint8_t x = static_cast<uint8_t>((crc >> 8) ^ byte);
  x ^= static_cast<uint8_t>(x >> 4);
  return static_cast<uint16_t>((crc << 8) ^ (static_cast<uint16_t>(x) << 12) ^
                               (static_cast<uint16_t>(x) << 5) ^ x);
}

uint16_t crc16(const void* data, size_t len);

}  // namespace softtwin

#endif
