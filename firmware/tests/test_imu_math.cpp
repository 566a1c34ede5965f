// BNO055 Euler -> protocol roll/pitch: checked against the docs/design.md definition of n.
#include <gtest/gtest.h>

#include <cmath>

#include "softtwin/imu_math.h"

using namespace softtwin;

namespace {

struct Vec {
  double x, y, z;
};

// docs/design.md: n = Rx(roll) Ry(pitch) e_z
Vec n_from_protocol(double roll_deg, double pitch_deg) {
  double r = roll_deg * M_PI / 180, p = pitch_deg * M_PI / 180;
  return {std::sin(p), -std::sin(r) * std::cos(p), std::cos(r) * std::cos(p)};
}

// BNO055, heading dropped: n = Ry(roll_bno) Rx(pitch_bno) e_z
Vec n_from_bno(double roll_bno_deg, double pitch_bno_deg) {
  double r = roll_bno_deg * M_PI / 180, p = pitch_bno_deg * M_PI / 180;
  return {std::sin(r) * std::cos(p), -std::sin(p), std::cos(r) * std::cos(p)};
}

int16_t lsb(double deg) { return static_cast<int16_t>(std::lround(deg * 16)); }

}  // namespace

TEST(ImuMath, SingleAxisTiltsMapOneToOne) {
  int16_t roll = 0, pitch = 0;
  bno055_euler_to_roll_pitch(0, lsb(30), 1, 1, roll, pitch);  // about x only
  EXPECT_EQ(roll, 3000);
  EXPECT_EQ(pitch, 0);
  bno055_euler_to_roll_pitch(lsb(-20), 0, 1, 1, roll, pitch);  // about y only
  EXPECT_EQ(roll, 0);
  EXPECT_EQ(pitch, -2000);
  bno055_euler_to_roll_pitch(0, lsb(-179.5), 1, 1, roll, pitch);  // upside down
  EXPECT_EQ(roll, -17950);
}

TEST(ImuMath, CombinedTiltsGiveTheSamePlatformAxisAsTheSensor) {
  for (double rb = -85; rb <= 85; rb += 17) {
    for (double pb = -175; pb <= 175; pb += 25) {
      int16_t roll = 0, pitch = 0;
      bno055_euler_to_roll_pitch(lsb(rb), lsb(pb), 1, 1, roll, pitch);
      Vec want = n_from_bno(rb, pb);
      Vec got = n_from_protocol(roll / 100.0, pitch / 100.0);
      EXPECT_NEAR(got.x, want.x, 2e-4) << rb << " " << pb;
      EXPECT_NEAR(got.y, want.y, 2e-4) << rb << " " << pb;
      EXPECT_NEAR(got.z, want.z, 2e-4) << rb << " " << pb;
      EXPECT_LE(std::abs(pitch), 9000);
      EXPECT_LE(std::abs(roll), 18000);
    }
  }
}

TEST(ImuMath, SignsFlipAnIMUMountedTheOtherWayRound) {
  int16_t roll = 0, pitch = 0;
  bno055_euler_to_roll_pitch(lsb(10), lsb(20), -1, -1, roll, pitch);
  int16_t roll2 = 0, pitch2 = 0;
  bno055_euler_to_roll_pitch(lsb(-10), lsb(-20), 1, 1, roll2, pitch2);
  EXPECT_EQ(roll, roll2);
  EXPECT_EQ(pitch, pitch2);
}
