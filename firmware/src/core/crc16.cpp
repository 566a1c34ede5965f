#include "softtwin/crc16.h"

namespace softtwin {

uint16_t crc16(const void* data, size_t len) {
  const uint8_t* p = static_cast<const uint8_t*>(data);
  uint16_t crc = CRC16_INIT;
  while (len--) crc = crc16_update(crc, *p++);
  return crc;
}

}  // namespace softtwin
