// Fuzz test of the receive path: >= 100000 seeded random and mutated lines. Asserts no crash,
// bounded buffers, and that nothing is executed from a line unless an independent reference
// checker (written here from the README, sharing no code with the firmware) says the line is
// itself a valid frame. Also built with ASan + UBSan (target firmware_fuzz_asan).
#include <gtest/gtest.h>

#include <cstdio>
#include <random>
#include <string>
#include <vector>

#include "rig.h"

using namespace softtwin;
using softtwin::test::Rig;

namespace {

// ------------------------------------------------------------------ reference checker
uint16_t ref_crc(const std::string& s) {
  uint16_t crc = 0xFFFF;
  for (unsigned char c : s) {
    crc ^= static_cast<uint16_t>(c << 8);
    for (int i = 0; i < 8; ++i) crc = static_cast<uint16_t>(crc & 0x8000 ? (crc << 1) ^ 0x1021 : crc << 1);
  }
  return crc;
}

struct RefFrame {
  bool valid = false;
  std::string verb;
  long seq = -1;
  std::vector<std::string> fields;
};

RefFrame ref_parse(std::string s) {  // s: one line without its LF
  RefFrame r;
  if (s.size() + 1 > config::LINE_MAX_BYTES) return r;
  if (!s.empty() && s.back() == '\r') s.pop_back();
  for (unsigned char c : s)
    if (c < 0x20 || c > 0x7E) return r;
  size_t star = s.rfind('*');
  if (star == std::string::npos) return r;
  std::string crc = s.substr(star + 1);
  if (crc.size() != 4 || crc.find_first_not_of("0123456789ABCDEF") != std::string::npos) return r;
  std::string body = s.substr(0, star);
  if (std::stoul(crc, nullptr, 16) != ref_crc(body)) return r;
  std::vector<std::string> tok;
  size_t start = 0;
  while (true) {
    size_t sp = body.find(' ', start);
    tok.push_back(body.substr(start, sp == std::string::npos ? std::string::npos : sp - start));
    if (sp == std::string::npos) break;
    start = sp + 1;
  }
  if (tok.size() < 2) return r;
  const std::string& verb = tok[0];
  if (verb.size() < 2 || verb.size() > 5 || verb.find_first_not_of("ABCDEFGHIJKLMNOPQRSTUVWXYZ") != std::string::npos)
    return r;
  const std::string& seq = tok[1];
  if (seq.empty() || seq.size() > 5 || seq.find_first_not_of("0123456789") != std::string::npos) return r;
  if (seq.size() > 1 && seq[0] == '0') return r;
  if (std::stol(seq) > 65535) return r;
  for (size_t i = 2; i < tok.size(); ++i) {
    if (tok[i].empty() || tok[i].size() > config::FIELD_MAX_CHARS || tok[i].find('*') != std::string::npos) return r;
  }
  r.valid = true;
  r.verb = verb;
  r.seq = std::stol(seq);
  r.fields.assign(tok.begin() + 2, tok.end());
  return r;
}

bool ref_canonical_int(const std::string& s, long lo, long hi, long& v) {
  if (s == "0") {
    v = 0;
    return lo <= 0 && 0 <= hi;
  }
  size_t i = s[0] == '-' ? 1 : 0;
  if (i >= s.size() || s[i] < '1' || s[i] > '9') return false;
  if (s.find_first_not_of("0123456789", i) != std::string::npos) return false;
  if (s.size() > 9) return false;
  v = std::stol(s);
  return lo <= v && v <= hi;
}

// The flat actuator index a valid pulse frame addresses, or -1.
int ref_pulse_target(const RefFrame& f) {
  if (!f.valid || (f.verb != "INF" && f.verb != "VNT") || f.fields.size() != 3) return -1;
  long m, a, ms;
  if (!ref_canonical_int(f.fields[0], 1, config::MODULES, m)) return -1;
  if (!ref_canonical_int(f.fields[1], 0, config::ACTUATORS[m - 1] - 1, a)) return -1;
  if (!ref_canonical_int(f.fields[2], 1, config::PULSE_MAX_MS, ms)) return -1;
  return config::actuators_before(static_cast<uint8_t>(m - 1)) + static_cast<int>(a);
}

std::vector<std::string> split_lines(const std::string& bytes) {
  std::vector<std::string> out;
  size_t start = 0;
  while (true) {
    size_t lf = bytes.find('\n', start);
    if (lf == std::string::npos) break;
    out.push_back(bytes.substr(start, lf - start));
    start = lf + 1;
  }
  return out;
}

// ------------------------------------------------------------------ generators
using Rng = std::mt19937_64;

std::string valid_pulse(Rng& rng) {
  std::uniform_int_distribution<int> seq(1, 32767), mod(1, config::MODULES), act(0, 2), ms(1, 2000);
  std::string verb = rng() % 2 ? "INF" : "VNT";
  return softtwin::test::seal(verb + " " + std::to_string(seq(rng)) + " " + std::to_string(mod(rng)) +
                              " " + std::to_string(act(rng)) + " " + std::to_string(ms(rng)));
}

std::string mutate(std::string s, Rng& rng) {
  int n = 1 + static_cast<int>(rng() % 3);
  for (int k = 0; k < n && !s.empty(); ++k) {
    size_t i = rng() % s.size();
    switch (rng() % 7) {
      case 0: s[i] = static_cast<char>(s[i] ^ (1 << (rng() % 8))); break;  // bit flip
      case 1: s[i] = static_cast<char>(rng() & 0xFF); break;                 // byte replaced
      case 2: s.insert(s.begin() + static_cast<long>(i), static_cast<char>(rng() & 0xFF)); break;
      case 3: s.erase(i, 1); break;
      case 4: s.resize(i); break;                                            // truncated
      case 5: s.insert(i, s.substr(i, rng() % 8)); break;                    // repeated run
      default: std::swap(s[i], s[rng() % s.size()]); break;
    }
  }
  if (s.empty() || s.back() != '\n') s += '\n';
  return s;
}

std::string random_bytes(Rng& rng) {
  std::string s(rng() % 300, '\0');
  for (auto& c : s) c = static_cast<char>(rng() & 0xFF);
  return s + "\n";
}

// Printable lines made of protocol-ish tokens, often with a correct CRC: they reach the
// grammar and command checks instead of stopping at the checksum.
std::string token_soup(Rng& rng) {
  static const char* verbs[] = {"INF", "VNT", "HB", "CLOSE", "RATE", "RESET", "HELLO", "FOO", "inf", "I", "INFLAT", ""};
  static const char* toks[] = {"0", "1", "2", "3", "-1", "01", "2000", "2001", "500", "x", "", "*", "-0", "+5",
                               "99999999999", "65535", "65536", "1.5", "3,3", "  "};
  std::string body = verbs[rng() % 12];
  int n = static_cast<int>(rng() % 6);
  for (int i = 0; i < n; ++i) body += std::string(" ") + toks[rng() % 20];
  if (rng() % 4 == 0) return body + "\n";
  return softtwin::test::seal(body, rng() % 5 == 0 ? "\r\n" : "\n");
}

struct Stats {
  long cases = 0, lines = 0, valid = 0, executed_pulses = 0, dropped = 0;
};

// Feeds one case to a fresh firmware (after HELLO 0) and checks it against the reference.
void run_case(const std::string& bytes, Stats& st) {
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  rig.take();
  uint32_t bad0 = rig.fw.rx_bad();
  rig.send_raw(bytes);
  while (!rig.hal.rx.empty()) {
    rig.hal.now += 1;
    rig.step();
    ASSERT_LE(rig.fw.reader().pending(), LineReader::CAPACITY);
  }
  std::vector<std::string> lines = split_lines(bytes);
  std::vector<RefFrame> refs;
  long answered_expected = 0, invalid = 0;
  for (const auto& l : lines) {
    refs.push_back(ref_parse(l));
    if (!refs.back().valid) ++invalid;
    else if (refs.back().verb != "HB") ++answered_expected;
  }
  st.cases++;
  st.lines += static_cast<long>(lines.size());
  st.valid += static_cast<long>(lines.size()) - invalid;
  st.dropped += invalid;
  ASSERT_EQ(rig.fw.rx_bad() - bad0, static_cast<uint32_t>(invalid)) << bytes;
  ASSERT_EQ(static_cast<long>(rig.answers().size()), answered_expected) << bytes;
  for (uint8_t i = 0; i < config::TOTAL_ACTUATORS; ++i) {
    if (rig.fw.valves().state(i) == ValveState::CLOSED) continue;
    bool justified = false;
    for (const auto& r : refs)
      if (ref_pulse_target(r) == i) justified = true;
    ASSERT_TRUE(justified) << "actuator " << int(i) << " opened by a line that is no valid pulse: " << bytes;
    st.executed_pulses++;
  }
  // The other direction: a lone valid, new, in-range pulse must be carried out.
  if (refs.size() == 1 && ref_pulse_target(refs[0]) >= 0 && refs[0].seq >= 1 && refs[0].seq <= 32767) {
    ASSERT_NE(rig.fw.valves().state(static_cast<uint8_t>(ref_pulse_target(refs[0]))), ValveState::CLOSED) << bytes;
  }
  ASSERT_EQ(rig.hal.both_open_events, 0u);
}

}  // namespace

TEST(Fuzz, NoCorruptedLineIsEverExecutedAndBuffersStayBounded) {
  Rng rng(20240611);
  Stats st;
  const long kMutated = 70000, kRandom = 20000, kSoup = 30000;
  for (long i = 0; i < kMutated; ++i) {
    run_case(mutate(valid_pulse(rng), rng), st);
    if (HasFatalFailure()) return;
  }
  for (long i = 0; i < kRandom; ++i) {
    run_case(random_bytes(rng), st);
    if (HasFatalFailure()) return;
  }
  for (long i = 0; i < kSoup; ++i) {
    run_case(token_soup(rng), st);
    if (HasFatalFailure()) return;
  }
  std::printf("[ measured ] fuzz: %ld cases, %ld lines (%ld valid frames, %ld dropped), "
              "%ld pulses executed, 0 violations\n",
              st.cases, st.lines, st.valid, st.dropped, st.executed_pulses);
  EXPECT_GE(st.cases, 100000);
  EXPECT_GT(st.valid, 1000);  // the soup reaches the command checks
}

TEST(Fuzz, ALongRandomStreamNeverOpensAValveAndFramesAroundItStillWork) {
  Rng rng(7);
  Rig rig;
  ASSERT_EQ(rig.command("HELLO 0"), "VER");
  std::string stream;
  for (int chunk = 0; chunk < 400; ++chunk) {
    std::string junk(rng() % 3000, '\0');
    for (auto& c : junk) c = static_cast<char>(rng() & 0xFF);
    stream += junk + softtwin::test::seal("HB " + std::to_string(chunk));
  }
  long invalid = 0;
  for (const auto& l : split_lines(stream))
    if (!ref_parse(l).valid) ++invalid;
  rig.send_raw(stream);
  while (!rig.hal.rx.empty()) {
    rig.hal.now += 1;
    rig.step();
    ASSERT_LE(rig.fw.reader().pending(), LineReader::CAPACITY);
    ASSERT_FALSE(rig.hal.any_pin_open());
  }
  EXPECT_EQ(rig.fw.rx_bad(), static_cast<uint32_t>(invalid));
  EXPECT_EQ(rig.command("INF 1 1 0 100"), "ACK");
  EXPECT_TRUE(rig.hal.inflate_pin[0]);
}
