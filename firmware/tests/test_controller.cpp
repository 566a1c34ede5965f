// Protocol behaviour of the firmware core: handshake, sequence window, commands, refusals,
// emergency stop, telemetry content and rates, sensor status reporting, TX congestion.
#include <gtest/gtest.h>

#include <map>
#include <string>

#include "rig.h"

using namespace softtwin;
using softtwin::test::Rig;
using softtwin::test::seal;
using softtwin::test::Sent;

namespace {

std::vector<Sent> of_verb(const std::vector<Sent>& frames, const std::string& verb) {
  std::vector<Sent> out;
  for (const auto& f : frames)
    if (f.verb() == verb) out.push_back(f);
  return out;
}

// A rig whose sensors all report OK, after HELLO 0.
Rig& ready(Rig& rig) {
  for (uint8_t m = 0; m < config::MODULES; ++m) rig.hal.tof[m].push_back({rig.hal.now, 50, TOF_OK});
  EXPECT_EQ(rig.command("HELLO 0"), "VER");
  rig.run(25);
  rig.take();
  return rig;
}

}  // namespace

TEST(Boot, SendsBootWithVersionAndCauseAndKeepsEveryValveClosed) {
  Rig rig(0, false);
  rig.fw.begin(ResetCause::WDT);
  auto frames = rig.take();
  ASSERT_EQ(frames.size(), 1u);
  EXPECT_EQ(frames[0].line + "\n", seal("BOOT 0 1.0.0 WDT"));
  EXPECT_FALSE(rig.hal.any_pin_open());
  EXPECT_EQ(rig.hal.valve_writes, config::TOTAL_ACTUATORS);  // each driven closed once
}

TEST(Handshake, HelloIsAnsweredWithVerCarryingTheConfiguration) {
  Rig rig;
  rig.take();
  rig.send("HELLO 7");
  rig.step();
  auto a = rig.answers();
  ASSERT_EQ(a.size(), 1u);
  EXPECT_EQ(a[0].line + "\n", seal("VER 1 7 1 1.0.0 2 3,3 2000 6000 300"));
}

TEST(SequenceWindow, RefusesCommandsBeforeTheFirstHello) {
  Rig rig;
  EXPECT_EQ(rig.command("INF 1 1 0 500"), "NAK STALE");
  EXPECT_EQ(rig.command("HB 2"), "NONE");
  EXPECT_FALSE(rig.hal.any_pin_open());
  EXPECT_EQ(rig.command("HELLO 3"), "VER");
  EXPECT_EQ(rig.command("INF 4 1 0 500"), "ACK");
  EXPECT_TRUE(rig.hal.inflate_pin[0]);
}

TEST(SequenceWindow, AnswersADuplicateAgainButExecutesItOnce) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  EXPECT_EQ(rig.command("INF 1 1 0 500"), "ACK");
  uint32_t executed = rig.fw.executed();
  rig.run(200);
  EXPECT_EQ(rig.command("INF 1 1 0 500"), "ACK");  // a retransmission
  EXPECT_EQ(rig.fw.executed(), executed);
  rig.run(300);  // the first pulse (500 ms) ends on time: it was not restarted
  EXPECT_FALSE(rig.hal.inflate_pin[0]);
  EXPECT_EQ(rig.fw.valves().fill_ms(0), 500);
}

TEST(SequenceWindow, RepeatsTheSameNakForADuplicateOfARefusedCommand) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  EXPECT_EQ(rig.command("VNT 1 1 0 3000"), "NAK RANGE");
  EXPECT_EQ(rig.command("VNT 1 1 0 3000"), "NAK RANGE");
  rig.take();
  rig.send("VNT 1 1 0 3000");
  rig.step();
  auto a = rig.answers();
  ASSERT_EQ(a.size(), 1u);
  EXPECT_EQ(a[0].num(2), 1);  // ref = the duplicate's seq
}

TEST(SequenceWindow, RefusesStaleAndReplayedFramesAcrossTheWrap) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 65535"), "VER");
  EXPECT_EQ(rig.command("INF 65535 1 0 10"), "NAK STALE");  // seq of the HELLO itself
  EXPECT_EQ(rig.command("INF 0 1 0 10"), "ACK");
  EXPECT_EQ(rig.command("INF 32767 1 0 10"), "ACK");        // d = 32767: newest allowed
  EXPECT_EQ(rig.command("INF 0 1 0 10"), "NAK STALE");      // replay
  EXPECT_EQ(rig.command("INF 32768 1 1 10"), "ACK");
}

TEST(Commands, RefuseInTheReadmesOrderOfChecks) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  EXPECT_EQ(rig.command("FOO 1 a"), "NAK UNKNOWN");
  EXPECT_EQ(rig.command("INF 2 9 0 x"), "NAK SYNTAX");  // SYNTAX before RANGE
  EXPECT_EQ(rig.command("INF 3 9 0 5"), "NAK RANGE");
  EXPECT_EQ(rig.command("ESTOP 4"), "ACK");
  EXPECT_EQ(rig.command("INF 5 1 9 500"), "NAK RANGE");  // RANGE before FAULT
  EXPECT_EQ(rig.command("INF 6 1 0 500"), "NAK FAULT");
  EXPECT_EQ(rig.command("VNT 7 1 0 500"), "NAK FAULT");
  EXPECT_EQ(rig.command("RATE 8 20"), "ACK");
  EXPECT_EQ(rig.command("HELLO 9 x"), "NAK SYNTAX");
  EXPECT_EQ(rig.command("INF 10 1 0 500"), "NAK FAULT");  // window kept by the bad HELLO
}

TEST(Commands, NewPulseReplacesTheRunningOneAndNeverOpensBothValves) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  EXPECT_EQ(rig.command("INF 1 1 0 2000"), "ACK");
  EXPECT_TRUE(rig.hal.inflate_pin[0]);
  rig.run(100);
  EXPECT_EQ(rig.command("VNT 2 1 0 200"), "ACK");
  EXPECT_FALSE(rig.hal.inflate_pin[0]);
  EXPECT_TRUE(rig.hal.vent_pin[0]);
  EXPECT_EQ(rig.command("INF 3 1 0 50"), "ACK");
  EXPECT_TRUE(rig.hal.inflate_pin[0]);
  EXPECT_FALSE(rig.hal.vent_pin[0]);
  rig.run(60);
  EXPECT_FALSE(rig.hal.any_pin_open());
  EXPECT_EQ(rig.hal.both_open_events, 0u);
}

TEST(Commands, CloseClosesEveryValveNow) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  ASSERT_EQ(rig.command("INF 1 1 0 1000"), "ACK");
  ASSERT_EQ(rig.command("VNT 2 2 2 1000"), "ACK");
  EXPECT_EQ(rig.valves(), "I----V");
  EXPECT_EQ(rig.command("CLOSE 3"), "ACK");
  EXPECT_EQ(rig.valves(), "------");
  EXPECT_FALSE(rig.hal.any_pin_open());
}

TEST(EmergencyStop, CommandVentsEveryActuatorAndLatchesUntilReset) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  ASSERT_EQ(rig.command("INF 1 1 0 1000"), "ACK");
  EXPECT_EQ(rig.command("ESTOP 2"), "ACK");
  EXPECT_EQ(rig.valves(), "VVVVVV");
  EXPECT_EQ(rig.fw.faults() & FAULT_ESTOP, FAULT_ESTOP);
  EXPECT_EQ(rig.command("INF 3 1 0 500"), "NAK FAULT");
  rig.send("HB 4");
  rig.run(config::PULSE_MAX_MS);  // the vents run for pulse_max_ms
  EXPECT_EQ(rig.valves(), "------");
  EXPECT_EQ(rig.command("RESET 5"), "ACK");
  EXPECT_EQ(rig.fw.faults() & FAULT_ESTOP, 0);
  EXPECT_EQ(rig.command("INF 6 1 0 500"), "ACK");
  EXPECT_EQ(rig.hal.both_open_events, 0u);
}

TEST(EmergencyStop, InputPressVentsLatchesAndBlocksResetWhilePressed) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  ASSERT_EQ(rig.command("INF 1 2 1 1000"), "ACK");
  rig.hal.estop = true;
  rig.step();
  EXPECT_EQ(rig.valves(), "VVVVVV");
  EXPECT_EQ(rig.fw.faults() & (FAULT_ESTOP | FAULT_ESTOP_INPUT), FAULT_ESTOP | FAULT_ESTOP_INPUT);
  EXPECT_EQ(rig.command("RESET 2"), "NAK FAULT");
  EXPECT_EQ(rig.command("INF 3 1 0 100"), "NAK FAULT");
  rig.hal.estop = false;
  rig.step();
  EXPECT_EQ(rig.fw.faults() & FAULT_ESTOP_INPUT, 0);
  EXPECT_EQ(rig.fw.faults() & FAULT_ESTOP, FAULT_ESTOP);  // still latched
  EXPECT_EQ(rig.command("RESET 4"), "ACK");
  EXPECT_EQ(rig.fw.faults() & FAULT_ESTOP, 0);
}

TEST(EmergencyStop, WatchdogDoesNotCutTheVentsOfAnEmergencyStop) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  rig.hal.estop = true;
  rig.run(config::WATCHDOG_MS + 50);  // host silent
  EXPECT_EQ(rig.fw.faults() & FAULT_WATCHDOG, FAULT_WATCHDOG);
  EXPECT_EQ(rig.valves(), "VVVVVV");
  rig.run(config::PULSE_MAX_MS);
  EXPECT_EQ(rig.valves(), "------");
}

TEST(Telemetry, StatusFrameReportsFaultsValvesFillsAndDroppedLines) {
  Rig rig;
  ready(rig);
  rig.send_raw("garbage\n");
  ASSERT_EQ(rig.command("INF 1 1 0 100"), "ACK");
  ASSERT_EQ(rig.command("VNT 2 2 2 100"), "ACK");
  rig.run(50);
  auto sta = of_verb(rig.take(), "STA");
  ASSERT_FALSE(sta.empty());
  const Sent& s = sta.back();
  ASSERT_EQ(s.words.size(), 7u);
  EXPECT_EQ(s.words[3], "0");
  EXPECT_EQ(s.words[4], "I----V");
  EXPECT_EQ(s.words[6], "1");  // rx_bad
  // fills: actuator 0 has inflated for ~the time since its INF
  long fill0 = std::stol(s.words[5].substr(0, s.words[5].find(',')));
  EXPECT_NEAR(fill0, static_cast<long>(s.num(2)) - (1000 + 25 + 2), 2);
  EXPECT_EQ(s.words[5].substr(s.words[5].find(',')), ",0,0,0,0,0");
}

TEST(Telemetry, StatusFramesFollowTheRateCommand) {
  Rig rig;
  ready(rig);
  auto count_sta = [&](uint32_t ms) {
    rig.take();
    for (uint32_t t = 0; t < ms; t += 100) {
      rig.send("HB 1");  // keep the watchdog fed
      rig.run(100);
    }
    return of_verb(rig.take(), "STA").size();
  };
  EXPECT_NEAR(static_cast<double>(count_sta(1000)), 50, 1);
  ASSERT_EQ(rig.command("RATE 1 10"), "ACK");
  EXPECT_NEAR(static_cast<double>(count_sta(1000)), 10, 1);
  ASSERT_EQ(rig.command("RATE 2 100"), "ACK");
  EXPECT_NEAR(static_cast<double>(count_sta(1000)), 100, 1);
  EXPECT_EQ(rig.fw.rate_hz(), 100);
}

TEST(Telemetry, ImuFramesComeAtTheRateWithTheirSampleTime) {
  Rig rig;
  ready(rig);
  rig.hal.imu_roll = -1250;
  rig.hal.imu_pitch = 300;
  rig.run(200, 1);
  auto imu = of_verb(rig.take(), "IMU");
  ASSERT_GE(imu.size(), 18u);  // 2 modules x ~10 ticks
  EXPECT_EQ(imu[0].words.size(), 8u);
  EXPECT_EQ(imu[0].words[4], "-1250");
  EXPECT_EQ(imu[0].words[5], "300");
  EXPECT_EQ(imu[0].words[6], "3");
  EXPECT_EQ(imu[0].words[7], "0");
}

TEST(Sensors, TofReadingsAreForwardedWithTheirSampleTime) {
  Rig rig;
  ready(rig);
  rig.hal.tof[0].push_back({rig.hal.now + 5, 49, TOF_OK});
  rig.hal.tof[1].push_back({rig.hal.now + 7, 1234, TOF_SIGNAL});
  uint32_t t0 = rig.hal.now;
  rig.run(10);
  auto tof = of_verb(rig.take(), "TOF");
  ASSERT_EQ(tof.size(), 2u);
  EXPECT_EQ(tof[0].line + "\n", seal("TOF " + tof[0].words[1] + " " + std::to_string(t0 + 5) + " 1 49 0"));
  EXPECT_EQ(tof[1].words[3], "2");
  EXPECT_EQ(tof[1].words[4], "0");  // mm is 0 unless the status is OK
  EXPECT_EQ(tof[1].words[5], "4");
  EXPECT_EQ(rig.fw.faults() & FAULT_SENSOR, FAULT_SENSOR);
}

TEST(Sensors, MissingSensorsAreReportedAndSetTheSensorFault) {
  Rig rig;
  rig.hal.imu_present[1] = false;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  rig.hal.tof[0].push_back({rig.hal.now, 0, TOF_NO_SENSOR});
  rig.run(50);
  auto frames = rig.take();
  auto tof = of_verb(frames, "TOF");
  ASSERT_FALSE(tof.empty());
  EXPECT_EQ(tof[0].words[5], "1");
  bool imu_missing = false;
  for (const auto& f : of_verb(frames, "IMU"))
    if (f.words[3] == "2" && f.words[7] == "1") imu_missing = true;
  EXPECT_TRUE(imu_missing);
  auto sta = of_verb(frames, "STA");
  ASSERT_FALSE(sta.empty());
  EXPECT_EQ(std::stoul(sta.back().words[3], nullptr, 16) & FAULT_SENSOR, FAULT_SENSOR);
  EXPECT_TRUE(rig.hal.fault_led);
}

TEST(Sensors, ASilentTofDriverIsReportedAsTimeout) {
  Rig rig;
  ready(rig);
  EXPECT_EQ(rig.fw.faults() & FAULT_SENSOR, 0);
  rig.take();
  for (int i = 0; i < 5; ++i) {
    rig.send("HB 1");
    rig.run(100);
  }
  auto tof = of_verb(rig.take(), "TOF");
  ASSERT_EQ(tof.size(), 2u);  // one per module after TOF_STALE_MS
  EXPECT_EQ(tof[0].words[5], "2");
  EXPECT_EQ(rig.fw.faults() & FAULT_SENSOR, FAULT_SENSOR);
}

TEST(Congestion, TelemetryIsDroppedWholeButAnswersStillGoOut) {
  Rig rig;
  ready(rig);
  rig.hal.room = 60;  // enough for an answer, not for telemetry plus the reserve
  uint32_t dropped = rig.fw.tx_dropped();
  rig.run(100);
  EXPECT_TRUE(rig.take().empty());
  EXPECT_GT(rig.fw.tx_dropped(), dropped);
  EXPECT_EQ(rig.command("INF 1 1 0 10"), "ACK");
  rig.hal.room = 4096;
  uint16_t seq_before = rig.fw.tx_seq();
  rig.run(25);
  auto frames = rig.take();
  ASSERT_FALSE(frames.empty());
  EXPECT_EQ(frames.front().num(1), seq_before);  // numbering went on through the drops
}

TEST(Clock, EverythingKeepsWorkingAcrossTheMillisWrap) {
  Rig rig(0xFFFFFFFFu - 400);
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  ASSERT_EQ(rig.command("INF 1 1 0 1000"), "ACK");
  for (int i = 0; i < 9; ++i) {
    rig.send("HB 1");
    rig.run(100);
  }
  EXPECT_TRUE(rig.hal.inflate_pin[0]);  // 902 ms in, the clock wrapped meanwhile
  rig.send("HB 1");
  rig.run(100);
  EXPECT_FALSE(rig.hal.inflate_pin[0]);
  EXPECT_EQ(rig.fw.valves().fill_ms(0), 1000);
  EXPECT_LT(rig.hal.now, 1000u);
  EXPECT_EQ(rig.fw.faults() & FAULT_WATCHDOG, 0);
  rig.run(config::WATCHDOG_MS + 1);
  EXPECT_EQ(rig.fw.faults() & FAULT_WATCHDOG, FAULT_WATCHDOG);
}

TEST(Telemetry, TwoModulesAt50HzFitTheLinkWithAQuarterToSpare) {
  // Realistic field widths: 7-digit t_ms, 5-digit seqs, 4-digit fills, TOF at ~7 Hz.
  Rig rig(1000000);
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  for (int a = 0; a < 6; ++a) {
    ASSERT_EQ(rig.command("INF " + std::to_string(a + 1) + " " + std::to_string(a / 3 + 1) + " " +
                          std::to_string(a % 3) + " 1500"), "ACK");
  }
  rig.run_fed(1600);
  rig.hal.imu_roll = -1250;
  rig.hal.imu_pitch = 300;
  auto feed_tof = [&](uint32_t ms) {
    for (uint32_t t = 0; t < ms; t += config::TOF_PERIOD_MS)
      for (uint8_t m = 0; m < config::MODULES; ++m)
        rig.hal.tof[m].push_back({rig.hal.now + t, 49, TOF_OK});
  };
  feed_tof(80000);
  rig.run_fed(70000);  // seqs reach 5 digits
  rig.take();
  size_t bytes0 = rig.hal.tx.size();
  rig.run_fed(10000);
  auto frames = rig.take();
  double seconds = 10.0;
  double bytes = static_cast<double>(rig.hal.tx.size() - bytes0);
  std::map<std::string, std::pair<int, size_t>> per;
  for (const auto& f : frames) {
    per[f.verb()].first++;
    per[f.verb()].second += f.line.size() + 1;
  }
  for (const auto& kv : per) {
    std::printf("[ measured ] %s: %.1f frames/s, %.1f bytes/frame\n", kv.first.c_str(),
                kv.second.first / seconds, static_cast<double>(kv.second.second) / kv.second.first);
  }
  double per_s = bytes / seconds;
  double link = config::BAUD / 10.0;  // 8N1: 10 bits a byte
  std::printf("[ measured ] telemetry, 2 modules at 50 Hz: %.0f bytes/s = %.1f %% of %.0f bytes/s "
              "(115200 8N1)\n", per_s, 100 * per_s / link, link);
  EXPECT_NEAR(per["STA"].first / seconds, 50, 1);
  EXPECT_NEAR(per["IMU"].first / seconds, 100, 2);
  EXPECT_LT(per_s / link, 0.75);
  EXPECT_EQ(rig.fw.tx_dropped(), 0u);
}
