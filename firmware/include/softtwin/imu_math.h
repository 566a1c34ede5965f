// BNO055 Euler angles -> the protocol's roll/pitch (docs/design.md: n = Rx(roll) Ry(pitch) e_z).
#ifndef SOFTTWIN_IMU_MATH_H
#define SOFTTWIN_IMU_MATH_H

#include <stdint.h>

namespace softtwin {

// The BNO055 (Windows format, intrinsic Z-Y-X, right-hand rule) reports the platform as
// R = Rz(heading) Ry(roll_bno) Rx(pitch_bno), angles in 1/16 degree: pitch_bno about x
// (+-180 deg), roll_bno about y (+-90 deg). Yaw is not used, so the platform axis is
// n = Ry(roll_bno) Rx(pitch_bno) e_z = [sin r cos p, -sin p, cos r cos p], and the protocol's
// angles follow from n: pitch = asin(n_x), roll = atan2(-n_y, n_z). For small tilts this is
// roll ~ pitch_bno, pitch ~ roll_bno; for large combined tilts the orders of the two
// rotations differ and the conversion is exact where a swap of names would not be.
// Results in centidegrees, rounded, within -18000..18000.
void bno055_euler_to_roll_pitch(int16_t roll_bno_16, int16_t pitch_bno_16, int8_t x_sign,
                                int8_t y_sign, int16_t& roll_cdeg, int16_t& pitch_cdeg);

}  // namespace softtwin

#endif
