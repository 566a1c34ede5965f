// Framing: CRC, line checks, grammar, line assembly, integer fields, outgoing frames.
#include <gtest/gtest.h>

#include <string>

#include "rig.h"
#include "softtwin/crc16.h"
#include "softtwin/frame.h"

using namespace softtwin;
using softtwin::test::seal;

namespace {

LineError check(const std::string& line_with_lf, Frame* out = nullptr) {
  Frame f;
  static std::string content;  // the frame's fields point into it: keep it alive
  content = line_with_lf;
  if (!content.empty() && content.back() == '\n') content.pop_back();
  LineError e = parse_line(content.data(), content.size(), f);
  if (out) *out = f;
  return e;
}

std::string field(const Frame& f, int i) { return std::string(f.field[i], f.field_len[i]); }

}  // namespace

TEST(Crc16, MatchesTheCcittFalseCheckValue) {
  EXPECT_EQ(crc16("123456789", 9), 0x29B1);
  EXPECT_EQ(crc16("", 0), 0xFFFF);
}

TEST(Crc16, ByteWiseUpdateEqualsTheBitwiseDefinition) {
  for (int seed = 0; seed < 256; ++seed) {
    uint16_t fast = CRC16_INIT, slow = CRC16_INIT;
    for (int i = 0; i < 40; ++i) {
      uint8_t b = static_cast<uint8_t>(seed * 31 + i * 17);
      fast = crc16_update(fast, b);
      slow ^= static_cast<uint16_t>(b << 8);
      for (int k = 0; k < 8; ++k)
        slow = static_cast<uint16_t>(slow & 0x8000 ? (slow << 1) ^ 0x1021 : slow << 1);
    }
    ASSERT_EQ(fast, slow);
  }
}

struct ValidCase {
  const char* body;
  const char* verb;
  unsigned seq;
  int nfields;
};

TEST(ParseLine, AcceptsEveryWellFormedFrame) {
  const ValidCase cases[] = {
      {"HELLO 0", "HELLO", 0, 0},
      {"HB 65535", "HB", 65535, 0},
      {"INF 2 1 0 500", "INF", 2, 3},
      {"VNT 3 2 2 1750", "VNT", 3, 3},
      {"RATE 7 50", "RATE", 7, 1},
      {"STA 18 5123 0 ------ 0,0,0,0,0,0 0", "STA", 18, 5},
      {"IMU 22 5231 2 -1250 300 3 0", "IMU", 22, 6},
      {"FOO 3 x y", "FOO", 3, 2},
      {"INF 10 1 0 0500", "INF", 10, 3},  // framing-valid; the command check says SYNTAX
      {"AB 1 a b c d e f g h i j", "AB", 1, 10},  // more fields than stored: still valid
  };
  for (const auto& c : cases) {
    Frame f;
    ASSERT_EQ(check(seal(c.body), &f), LineError::NONE) << c.body;
    EXPECT_STREQ(f.verb, c.verb);
    EXPECT_EQ(f.seq, c.seq);
    EXPECT_EQ(f.nfields, c.nfields);
  }
  Frame f;
  ASSERT_EQ(check(seal("INF 2 1 0 500"), &f), LineError::NONE);
  EXPECT_EQ(field(f, 0), "1");
  EXPECT_EQ(field(f, 1), "0");
  EXPECT_EQ(field(f, 2), "500");
}

TEST(ParseLine, ToleratesOneCrBeforeTheLf) {
  EXPECT_EQ(check(seal("HB 1", "\r\n")), LineError::NONE);
  EXPECT_EQ(check(seal("HB 1", "\r\r\n")), LineError::NON_PRINTABLE);
}

TEST(ParseLine, CountsEveryByteAgainstTheLineLimit) {
  const size_t limit = config::LINE_MAX_BYTES;
  // "ABCDE 65535 " + fields + "*XXXX\n": fields fill the rest exactly
  std::string body = "ABCDE 65535 " + std::string(config::FIELD_MAX_CHARS, 'b') + " " +
                     std::string(limit - 12 - 6 - config::FIELD_MAX_CHARS - 1, 'c');
  ASSERT_EQ(seal(body).size(), limit);
  EXPECT_EQ(check(seal(body)), LineError::NONE);
  EXPECT_EQ(check(seal(body + "c")), LineError::TOO_LONG);
  std::string shorter = body.substr(0, body.size() - 1);
  EXPECT_EQ(check(seal(shorter, "\r\n")), LineError::NONE);
  EXPECT_EQ(check(seal(body, "\r\n")), LineError::TOO_LONG);
}

struct BadCase {
  std::string line;
  LineError why;
};

TEST(ParseLine, DropsMalformedLinesWithTheFirstFailingReason) {
  std::string inf = seal("INF 2 1 0 500");
  std::string flipped = inf;
  flipped[12] ^= 1;  // 500 -> 501, CRC kept
  std::string lower = inf;
  for (size_t i = lower.size() - 5; i < lower.size() - 1; ++i) lower[i] = static_cast<char>(tolower(lower[i]));
  const BadCase cases[] = {
      {flipped, LineError::BAD_CHECKSUM},
      {"HB 1*0000\n", LineError::BAD_CHECKSUM},
      {"INF 2 1 0 500\n", LineError::NO_CHECKSUM},
      {"\n", LineError::NO_CHECKSUM},
      {"\r\n", LineError::NO_CHECKSUM},
      {"INF 2 1 0 500*\n", LineError::BAD_CHECKSUM_FORMAT},
      {inf.substr(0, inf.size() - 2) + "\n", LineError::BAD_CHECKSUM_FORMAT},
      {inf.substr(0, inf.size() - 1) + "0\n", LineError::BAD_CHECKSUM_FORMAT},
      {std::string("\x00\n", 2), LineError::NON_PRINTABLE},
      {seal("INF 2\t1 0 500"), LineError::NON_PRINTABLE},
      {seal("INF 2 1\r0 500"), LineError::NON_PRINTABLE},
      {seal("TOF 1 2 3 4 caf\xc3\xa9"), LineError::NON_PRINTABLE},
      {std::string(300, 'x') + "\n", LineError::TOO_LONG},
      {seal("INF 2 1  0 500"), LineError::GRAMMAR},
      {seal("INF 2 1 0 500 "), LineError::GRAMMAR},
      {seal(" INF 2 1 0 500"), LineError::GRAMMAR},
      {seal("inf 2 1 0 500"), LineError::GRAMMAR},
      {seal("I 2"), LineError::GRAMMAR},
      {seal("INFLAT 2"), LineError::GRAMMAR},
      {seal("IN2 2"), LineError::GRAMMAR},
      {seal("HB"), LineError::GRAMMAR},
      {seal("HB 01"), LineError::GRAMMAR},
      {seal("HB 65536"), LineError::GRAMMAR},
      {seal("HB 100000"), LineError::GRAMMAR},
      {seal("HB -1"), LineError::GRAMMAR},
      {seal("HB 1x"), LineError::GRAMMAR},
      {seal("INF 2 1*0 500"), LineError::GRAMMAR},
      {seal("XY 1 " + std::string(config::FIELD_MAX_CHARS + 1, 'a')), LineError::GRAMMAR},
      {seal(""), LineError::GRAMMAR},
  };
  EXPECT_EQ(check(lower), LineError::BAD_CHECKSUM_FORMAT);
  for (const auto& c : cases) {
    EXPECT_EQ(check(c.line), c.why) << "line: " << c.line;
  }
  EXPECT_EQ(check(seal("XY 1 " + std::string(config::FIELD_MAX_CHARS, 'a'))), LineError::NONE);
}

TEST(LineReader, ResynchronisesAtTheNextLf) {
  LineReader r;
  Frame f;
  std::string stream = seal("HB 1") + "garbage\n" + "INF 3 1 0 5" + seal("HB 2") + seal("HB 3");
  int frames = 0, dropped = 0;
  for (char c : stream) {
    auto e = r.feed(static_cast<uint8_t>(c), f);
    if (e == LineReader::FRAME) ++frames;
    if (e == LineReader::DROPPED) ++dropped;
  }
  EXPECT_EQ(frames, 2);   // HB 1, HB 3
  EXPECT_EQ(dropped, 2);  // garbage, INF...HB 2 merged
  EXPECT_EQ(f.seq, 3);
}

TEST(LineReader, DropsAnOversizedLineWholeAndKeepsItsBufferBounded) {
  LineReader r;
  Frame f;
  LineError why = LineError::NONE;
  for (int i = 0; i < 5000; ++i) {
    ASSERT_EQ(r.feed('A', f, &why), LineReader::NOTHING);
    ASSERT_LE(r.pending(), LineReader::CAPACITY);
  }
  EXPECT_EQ(r.feed('\n', f, &why), LineReader::DROPPED);
  EXPECT_EQ(why, LineError::TOO_LONG);
  std::string hb = seal("HB 9");
  LineReader::Event last = LineReader::NOTHING;
  for (char c : hb) last = r.feed(static_cast<uint8_t>(c), f);
  EXPECT_EQ(last, LineReader::FRAME);
  EXPECT_EQ(f.seq, 9);
}

TEST(ParseInt, AcceptsCanonicalDecimalOnly) {
  int32_t v = 0;
  EXPECT_EQ(parse_int("0", 1, -5, 5, v), IntResult::OK);
  EXPECT_EQ(v, 0);
  EXPECT_EQ(parse_int("-12", 3, -20, 5, v), IntResult::OK);
  EXPECT_EQ(v, -12);
  EXPECT_EQ(parse_int("2000", 4, 1, 2000, v), IntResult::OK);
  EXPECT_EQ(v, 2000);
  for (const char* s : {"07", "-0", "+5", "-", "1.5", "0x1F", "5ms", ""}) {
    EXPECT_EQ(parse_int(s, static_cast<uint8_t>(strlen(s)), -100000, 100000, v), IntResult::SYNTAX) << s;
  }
}

TEST(ParseInt, ReportsHugeWellFormedValuesAsRange) {
  int32_t v = 0;
  const char* huge = "99999999999999999999999";
  EXPECT_EQ(parse_int(huge, static_cast<uint8_t>(strlen(huge)), 1, 2000, v), IntResult::RANGE);
  EXPECT_EQ(parse_int("-99999999999", 12, -5, 5, v), IntResult::RANGE);
  EXPECT_EQ(parse_int("4294967297", 10, 1, 2, v), IntResult::RANGE);
  EXPECT_EQ(parse_int("2001", 4, 1, 2000, v), IntResult::RANGE);
}

TEST(FrameWriter, WritesBodyCrcAndLf) {
  FrameWriter w;
  w.begin("ACK", 19);
  w.sp().u32(1);
  uint8_t n = w.finish();
  EXPECT_EQ(std::string(w.data(), n), seal("ACK 19 1"));
}

TEST(FrameWriter, FormatsSignedHexAndExtremes) {
  FrameWriter w;
  w.begin("IMU", 65535);
  w.sp().u32(4294967295u).sp().i32(-18000).sp().i32(INT32_MIN).sp().hex(0).sp().hex(0x1F).sp().hex(0xFFFF);
  uint8_t n = w.finish();
  EXPECT_EQ(std::string(w.data(), n), seal("IMU 65535 4294967295 -18000 -2147483648 0 1F FFFF"));
}

TEST(FrameWriter, RefusesAFrameThatWouldExceedTheLineLimit) {
  FrameWriter w;
  w.begin("XY", 1);
  w.sp();
  for (int i = 0; i < 300; ++i) w.ch('a');
  EXPECT_EQ(w.finish(), 0);
  w.begin("XY", 1);
  w.sp();
  // "XY 1 " + the rest of the body: exactly the line limit with "*XXXX\n"
  for (int i = 0; i < config::LINE_MAX_BYTES - 6 - 5; ++i) w.ch('a');
  EXPECT_EQ(w.finish(), config::LINE_MAX_BYTES);
}
