// Minimal VL53L0X driver: address change, the ST API's default init (DataInit, StaticInit
// with reference SPADs and tuning, VHV + phase calibration) and continuous timed ranging.
// Every register access goes through i2c:: with its timeout, and the first failure makes
// the rest of a sequence a no-op, so a missing sensor costs one failed transaction.
// Simplification (as documented in Pololu's library, which follows the same ST sequence):
// no reference SPAD management, and the timing budget stays at the sensor's default (~33 ms).
#ifndef SOFTTWIN_AVR_VL53L0X_H
#define SOFTTWIN_AVR_VL53L0X_H

#include <stdint.h>

#include "i2c.h"

namespace softtwin {

class Vl53l0x {
 public:
  enum Result : uint8_t { NOT_READY = 0, SAMPLE, FAILED };

  // The sensor was just released by its XSHUT and answers at the default address: move it
  // to `address`, initialise it and start ranging every `period_ms`.
  bool begin(uint8_t address, uint16_t period_ms);
  // The sensor already has `address` (it stopped answering for a while): restart ranging.
  bool resume(uint8_t address, uint16_t period_ms);
  // Non-blocking: SAMPLE fills mm and status (softtwin::TofStatus).
  Result poll(uint16_t& mm, uint8_t& status);
  i2c::Status last_error() const { return error_; }

 private:
  void w(uint8_t reg, uint8_t v);
  void w16(uint8_t reg, uint16_t v);
  void w32(uint8_t reg, uint32_t v);
  uint8_t r(uint8_t reg);
  void rn(uint8_t reg, uint8_t* dst, uint8_t n);
  void wn(uint8_t reg, const uint8_t* src, uint8_t n);
  bool wait_for(uint8_t reg, uint8_t mask, bool until_set);
  bool init_sequence();
  bool ref_calibration(uint8_t vhv_init_byte);
  void start_continuous(uint16_t period_ms);
  bool model_id_ok();

  uint8_t addr_ = 0x29;
  uint8_t stop_variable_ = 0;
  bool failed_ = false;
  i2c::Status error_ = i2c::OK;
};

}  // namespace softtwin

#endif
