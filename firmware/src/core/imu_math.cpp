#include "softtwin/imu_math.h"

#include <math.h>

namespace softtwin {

namespace {
const float kDegPerLsb = 1.0f / 16.0f;
const float kRadPerDeg = 3.14159265358979f / 180.0f;

int16_t to_cdeg(float rad) {
  float c = rad / kRadPerDeg * 100.0f;
  c = c >= 0 ? c + 0.5f : c - 0.5f;
  if (c > 18000.0f) c = 18000.0f;
  if (c < -18000.0f) c = -18000.0f;
  return static_cast<int16_t>(c);
}
}  // namespace

void bno055_euler_to_roll_pitch(int16_t roll_bno_16, int16_t pitch_bno_16, int8_t x_sign,
                                int8_t y_sign, int16_t& roll_cdeg, int16_t& pitch_cdeg) {
  float p = static_cast<float>(pitch_bno_16) * x_sign * kDegPerLsb * kRadPerDeg;  // about x
  float r = static_cast<float>(roll_bno_16) * y_sign * kDegPerLsb * kRadPerDeg;   // about y
  float nx = sinf(r) * cosf(p);
  float ny = -sinf(p);
  float nz = cosf(r) * cosf(p);
  if (nx > 1.0f) nx = 1.0f;
  if (nx < -1.0f) nx = -1.0f;
  pitch_cdeg = to_cdeg(asinf(nx));
  roll_cdeg = to_cdeg(atan2f(-ny, nz));
}

}  // namespace softtwin
