// Valve scheduling, limits and the watchdog, on a simulated clock.
#include <gtest/gtest.h>

#include <cstdio>

#include "rig.h"

using namespace softtwin;
using softtwin::test::Rig;

namespace {

// Runs until every valve pin is closed; returns the simulated ms that took (or `limit`).
uint32_t run_until_closed(Rig& rig, uint32_t period_ms, uint32_t limit) {
  uint32_t t0 = rig.hal.now;
  while (rig.hal.any_pin_open() && rig.hal.now - t0 < limit) rig.run(period_ms, period_ms);
  return rig.hal.now - t0;
}

}  // namespace

TEST(Pulses, CloseAfterTheirDurationWithinOneLoopPeriod) {
  for (uint32_t period : {1u, 3u, 7u}) {
    Rig rig;
    ASSERT_EQ(rig.command("HELLO 0"), "VER");
    ASSERT_EQ(rig.command("INF 1 1 2 250"), "ACK");  // command() steps 1 ms
    rig.send("HB 2");
    uint32_t took = 1 + run_until_closed(rig, period, 1000);
    EXPECT_GE(took, 250u) << "period " << period;
    EXPECT_LE(took, 250u + period) << "period " << period;
    EXPECT_EQ(rig.fw.valves().fill_ms(2), 250) << "fill counts the commanded time only";
  }
}

TEST(Pulses, LongestPulseIsAcceptedAndLongerIsRefusedNotClipped) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  EXPECT_EQ(rig.command("INF 1 1 0 2001"), "NAK RANGE");
  EXPECT_FALSE(rig.hal.any_pin_open());
  EXPECT_EQ(rig.command("VNT 2 1 0 2001"), "NAK RANGE");
  EXPECT_EQ(rig.command("INF 3 1 0 2000"), "ACK");
  EXPECT_EQ(rig.fw.valves().remaining_ms(0), 2000);
}

TEST(Limits, CumulativeInflationIsRefusedWithLimitBeyondFillMax) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  uint16_t seq = 1;
  for (int i = 0; i < 3; ++i) {
    ASSERT_EQ(rig.command("INF " + std::to_string(seq++) + " 1 1 2000"), "ACK");
    for (int k = 0; k < 21; ++k) {
      rig.send("HB " + std::to_string(seq++));
      rig.run(100);
    }
  }
  EXPECT_EQ(rig.fw.valves().fill_ms(1), 6000);
  EXPECT_EQ(rig.fw.faults() & FAULT_FILL_LIMIT, FAULT_FILL_LIMIT);
  EXPECT_EQ(rig.command("INF " + std::to_string(seq++) + " 1 1 1"), "NAK LIMIT");
  EXPECT_FALSE(rig.hal.any_pin_open());
  EXPECT_EQ(rig.command("INF " + std::to_string(seq++) + " 1 0 2000"), "ACK");  // others unaffected
}

TEST(Limits, PulseThatWouldCrossFillMaxIsRefusedWhole) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  ASSERT_EQ(rig.command("INF 1 2 0 2000"), "ACK");
  rig.run_fed(2000);
  ASSERT_EQ(rig.command("INF 3 2 0 2000"), "ACK");
  rig.run_fed(2000);
  EXPECT_EQ(rig.fw.valves().fill_ms(3), 4000);
  EXPECT_EQ(rig.command("INF 5 2 0 2001"), "NAK RANGE");
  EXPECT_EQ(rig.command("INF 6 2 0 2000"), "ACK");   // exactly 6000
  rig.run_fed(1000);
  EXPECT_EQ(rig.command("INF 8 2 0 1500"), "NAK LIMIT");  // ~5000 + 1500 > 6000
  EXPECT_TRUE(rig.hal.inflate_pin[3]) << "a refusal leaves the running pulse alone";
  uint16_t fill = rig.fw.valves().fill_ms(3);
  // command() advances 1 ms first: exactly what is left up to fill_max_ms is allowed
  uint16_t room = static_cast<uint16_t>(config::FILL_MAX_MS - fill - 1);
  EXPECT_EQ(rig.command("INF 9 2 0 " + std::to_string(room + 1)), "NAK LIMIT");
  EXPECT_EQ(rig.command("INF 10 2 0 " + std::to_string(room - 1)), "ACK");
}

TEST(Limits, VentingLowersTheFillAtOneOverVentRatio) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  ASSERT_EQ(rig.command("INF 1 1 0 2000"), "ACK");
  rig.run_fed(2000);
  ASSERT_EQ(rig.command("VNT 3 1 0 700"), "ACK");
  rig.run_fed(800);
  // 2000 - 700 / 3.5 = 1800 exactly (units of 1/7 ms: 14000 - 1400)
  EXPECT_EQ(rig.fw.valves().fill_units(0), 1800 * 7);
  EXPECT_EQ(rig.fw.valves().fill_ms(0), 1800);
  ASSERT_EQ(rig.command("VNT 5 1 0 2000"), "ACK");
  rig.run_fed(2000);
  ASSERT_EQ(rig.command("VNT 7 1 0 2000"), "ACK");
  rig.run_fed(2000);
  ASSERT_EQ(rig.command("VNT 9 1 0 2000"), "ACK");
  rig.run_fed(2000);
  EXPECT_EQ(rig.fw.valves().fill_units(0), 1800 * 7 - 6000 * 2);  // 300 ms of venting left
  EXPECT_EQ(rig.fw.valves().fill_ms(0), 86);                      // 600 / 7, rounded up
  ASSERT_EQ(rig.command("VNT 11 1 0 2000"), "ACK");
  rig.run_fed(2000);
  EXPECT_EQ(rig.fw.valves().fill_units(0), 0) << "never below 0";
}

TEST(Watchdog, ClosesEveryValveWithin300msPlusOneLoopPeriodOfTheLastFrame) {
  for (uint32_t period : {1u, 2u, 5u, 10u}) {
    Rig rig;
    ASSERT_EQ(rig.command("HELLO 0"), "VER");
    rig.send("INF 1 1 0 2000");
    rig.send("VNT 2 2 1 2000");
    rig.hal.now += period;
    rig.step();  // the last valid frames arrive in this step
    ASSERT_TRUE(rig.hal.inflate_pin[0] && rig.hal.vent_pin[4]);
    uint32_t took = run_until_closed(rig, period, 5000);
    std::printf("[ measured ] watchdog close latency %u ms after the last valid frame "
                "(loop period %u ms, limit %u + %u)\n",
                took, period, config::WATCHDOG_MS, period);
    EXPECT_GE(took, config::WATCHDOG_MS);
    EXPECT_LE(took, config::WATCHDOG_MS + period);
    EXPECT_EQ(rig.fw.faults() & FAULT_WATCHDOG, FAULT_WATCHDOG);
  }
}

TEST(Watchdog, IsFedByEveryValidFrameEvenRefusedOnes) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  ASSERT_EQ(rig.command("INF 1 1 0 2000"), "ACK");
  for (int i = 0; i < 9; ++i) {
    rig.run(200);
    rig.send(i % 2 ? "HB 2" : "FOO 1");  // a stale/unknown frame still proves the host alive
  }
  rig.step();
  EXPECT_TRUE(rig.hal.inflate_pin[0]);
  EXPECT_EQ(rig.fw.faults() & FAULT_WATCHDOG, 0);
}

TEST(Watchdog, IsNotFedByCorruptedLines) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  ASSERT_EQ(rig.command("INF 1 1 0 2000"), "ACK");
  for (int i = 0; i < 40; ++i) {
    rig.send_raw("HB 2*0000\n");
    rig.run(10);
  }
  EXPECT_FALSE(rig.hal.any_pin_open());
  EXPECT_EQ(rig.fw.faults() & FAULT_WATCHDOG, FAULT_WATCHDOG);
}

TEST(Watchdog, ClearsOnTheNextValidFrameWithoutResumingThePulse) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  ASSERT_EQ(rig.command("INF 1 1 0 2000"), "ACK");
  rig.run(400);
  ASSERT_FALSE(rig.hal.any_pin_open());
  EXPECT_EQ(rig.command("HB 2"), "NONE");
  EXPECT_EQ(rig.fw.faults() & FAULT_WATCHDOG, 0);
  rig.run(10);
  EXPECT_FALSE(rig.hal.any_pin_open());
  EXPECT_EQ(rig.fw.valves().fill_ms(0), 300);  // stopped counting when the valve closed
}

TEST(Watchdog, IsArmedFromBootSoASilentHostIsReported) {
  Rig rig;
  rig.run(config::WATCHDOG_MS - 1);
  EXPECT_EQ(rig.fw.faults() & FAULT_WATCHDOG, 0);
  rig.run(1);
  EXPECT_EQ(rig.fw.faults() & FAULT_WATCHDOG, FAULT_WATCHDOG);
}
