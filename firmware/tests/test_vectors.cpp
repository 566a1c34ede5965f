// The shared vectors of protocol/serial/vectors.json, run against the C++ core exactly as the
// Python tests run them against softtwin.protocol. The file's path comes from CMake
// (SOFTTWIN_VECTORS); it can be overridden with the environment variable of the same name.
#include <gtest/gtest.h>

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <map>
#include <memory>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include "rig.h"
#include "softtwin/crc16.h"
#include "softtwin/frame.h"

using namespace softtwin;
using softtwin::test::Rig;

namespace {

// ------------------------------------------------------------------ a small JSON reader
struct Json {
  enum Type { NUL, BOOL, NUMBER, STRING, ARRAY, OBJECT } type = NUL;
  bool b = false;
  long long n = 0;
  std::string s;
  std::vector<Json> arr;
  std::vector<std::pair<std::string, Json>> obj;

  const Json* get(const std::string& key) const {
    for (const auto& kv : obj)
      if (kv.first == key) return &kv.second;
    return nullptr;
  }
  const Json& at(const std::string& key) const {
    const Json* j = get(key);
    if (!j) throw std::runtime_error("vectors.json: missing key " + key);
    return *j;
  }
};

class JsonParser {
 public:
  explicit JsonParser(const std::string& text) : t_(text) {}
  Json parse() {
    Json j = value();
    ws();
    if (i_ != t_.size()) fail("trailing data");
    return j;
  }

 private:
  [[noreturn]] void fail(const char* what) {
    throw std::runtime_error(std::string("vectors.json: ") + what + " at byte " + std::to_string(i_));
  }
  void ws() {
    while (i_ < t_.size() && (t_[i_] == ' ' || t_[i_] == '\n' || t_[i_] == '\r' || t_[i_] == '\t')) ++i_;
  }
  char peek() {
    ws();
    if (i_ >= t_.size()) fail("unexpected end");
    return t_[i_];
  }
  void expect(char c) {
    if (peek() != c) fail("unexpected character");
    ++i_;
  }
  Json value() {
    char c = peek();
    Json j;
    if (c == '{') {
      j.type = Json::OBJECT;
      ++i_;
      if (peek() == '}') { ++i_; return j; }
      while (true) {
        std::string k = string();
        expect(':');
        j.obj.emplace_back(k, value());
        if (peek() == ',') { ++i_; continue; }
        expect('}');
        return j;
      }
    }
    if (c == '[') {
      j.type = Json::ARRAY;
      ++i_;
      if (peek() == ']') { ++i_; return j; }
      while (true) {
        j.arr.push_back(value());
        if (peek() == ',') { ++i_; continue; }
        expect(']');
        return j;
      }
    }
    if (c == '"') {
      j.type = Json::STRING;
      j.s = string();
      return j;
    }
    if (t_.compare(i_, 4, "true") == 0) { i_ += 4; j.type = Json::BOOL; j.b = true; return j; }
    if (t_.compare(i_, 5, "false") == 0) { i_ += 5; j.type = Json::BOOL; return j; }
    if (t_.compare(i_, 4, "null") == 0) { i_ += 4; return j; }
    size_t start = i_;
    if (t_[i_] == '-') ++i_;
    while (i_ < t_.size() && isdigit(static_cast<unsigned char>(t_[i_]))) ++i_;
    if (i_ < t_.size() && (t_[i_] == '.' || t_[i_] == 'e' || t_[i_] == 'E')) fail("non-integer number");
    if (start == i_) fail("bad value");
    j.type = Json::NUMBER;
    j.n = std::stoll(t_.substr(start, i_ - start));
    return j;
  }
  std::string string() {
    expect('"');
    std::string out;
    while (true) {
      if (i_ >= t_.size()) fail("unterminated string");
      char c = t_[i_++];
      if (c == '"') return out;
      if (c != '\\') { out += c; continue; }
      char e = t_[i_++];
      switch (e) {
        case '"': out += '"'; break;
        case '\\': out += '\\'; break;
        case '/': out += '/'; break;
        case 'b': out += '\b'; break;
        case 'f': out += '\f'; break;
        case 'n': out += '\n'; break;
        case 'r': out += '\r'; break;
        case 't': out += '\t'; break;
        case 'u': {
          unsigned cp = static_cast<unsigned>(std::stoul(t_.substr(i_, 4), nullptr, 16));
          i_ += 4;
          if (cp < 0x80) {
            out += static_cast<char>(cp);
          } else if (cp < 0x800) {
            out += static_cast<char>(0xC0 | (cp >> 6));
            out += static_cast<char>(0x80 | (cp & 0x3F));
          } else {
            out += static_cast<char>(0xE0 | (cp >> 12));
            out += static_cast<char>(0x80 | ((cp >> 6) & 0x3F));
            out += static_cast<char>(0x80 | (cp & 0x3F));
          }
          break;
        }
        default: fail("bad escape");
      }
    }
  }
  const std::string& t_;
  size_t i_ = 0;
};

std::string unhex(const std::string& hex) {
  std::string out;
  for (size_t i = 0; i + 1 < hex.size(); i += 2)
    out += static_cast<char>(std::stoul(hex.substr(i, 2), nullptr, 16));
  return out;
}

std::string vectors_path() {
  const char* env = std::getenv("SOFTTWIN_VECTORS");
  return env && *env ? env : SOFTTWIN_VECTORS;
}

// Loaded once; null (and a loud message) when the file is absent.
const Json* vectors() {
  static std::unique_ptr<Json> doc;
  static bool tried = false;
  if (!tried) {
    tried = true;
    std::ifstream in(vectors_path(), std::ios::binary);
    if (!in) {
      std::fprintf(stderr,
                   "\n*** WARNING: shared protocol vectors not found at %s ***\n"
                   "*** the vectors tests are SKIPPED; the firmware's own tables still run ***\n\n",
                   vectors_path().c_str());
      return nullptr;
    }
    std::stringstream ss;
    ss << in.rdbuf();
    doc.reset(new Json(JsonParser(ss.str()).parse()));
  }
  return doc.get();
}

#define LOAD_SECTION(var, name)                                                    \
  const Json* doc_ = vectors();                                                    \
  if (!doc_) GTEST_SKIP() << "vectors.json not found at " << vectors_path();       \
  const Json& var = doc_->at(name);                                                \
  ASSERT_EQ(var.type, Json::ARRAY);                                                \
  ASSERT_FALSE(var.arr.empty())

std::string name_of(const Json& v) {
  const Json* n = v.get("name");
  return n ? n->s : "?";
}

// A line as the frame parser gets it: without its final LF (a CR before it stays).
LineError check_line(const std::string& bytes, Frame& f) {
  static std::string content;  // the frame's fields point into it: keep it alive
  content = bytes;
  if (!content.empty() && content.back() == '\n') content.pop_back();
  return parse_line(content.data(), content.size(), f);
}

}  // namespace

TEST(Vectors, DescribeTheSameRobotAsConfigH) {
  const Json* doc = vectors();
  if (!doc) GTEST_SKIP() << "vectors.json not found at " << vectors_path();
  EXPECT_EQ(doc->at("version").n, config::PROTO_VERSION);
  const Json& robot = doc->at("robot");
  EXPECT_EQ(robot.at("modules").n, config::MODULES);
  std::string actuators;
  for (uint8_t m = 0; m < config::MODULES; ++m)
    actuators += (m ? "," : "") + std::to_string(config::ACTUATORS[m]);
  EXPECT_EQ(robot.at("actuators").s, actuators);
  EXPECT_EQ(robot.at("pulse_max_ms").n, config::PULSE_MAX_MS);
  EXPECT_EQ(robot.at("fill_max_ms").n, config::FILL_MAX_MS);
  EXPECT_EQ(robot.at("watchdog_ms").n, config::WATCHDOG_MS);
  EXPECT_EQ(robot.at("rate_min_hz").n, config::RATE_MIN_HZ);
  EXPECT_EQ(robot.at("rate_max_hz").n, config::RATE_MAX_HZ);
}

TEST(Vectors, CrcMatchesEveryCrcVector) {
  LOAD_SECTION(section, "crc");
  for (const Json& v : section.arr) {
    std::string data = unhex(v.at("data_hex").s);
    char got[5];
    std::snprintf(got, sizeof got, "%04X", crc16(data.data(), data.size()));
    EXPECT_EQ(got, v.at("crc").s) << v.at("data_hex").s;
  }
}

TEST(Vectors, FramingVectorsParseOrDropWithTheSameReason) {
  LOAD_SECTION(section, "framing");
  for (const Json& v : section.arr) {
    Frame f;
    LineError e = check_line(unhex(v.at("line_hex").s), f);
    bool valid = v.at("valid").b;
    if (!valid) {
      EXPECT_STREQ(line_error_name(e), v.at("reason").s.c_str()) << name_of(v);
      continue;
    }
    ASSERT_EQ(e, LineError::NONE) << name_of(v) << ": " << line_error_name(e);
    EXPECT_EQ(f.verb, v.at("verb").s) << name_of(v);
    EXPECT_EQ(f.seq, v.at("seq").n) << name_of(v);
    EXPECT_EQ(f.nfields, v.at("nfields").n) << name_of(v);
    std::string fields;
    for (uint8_t i = 0; i < f.nfields && i < config::MAX_FIELDS; ++i)
      fields += (i ? " " : "") + std::string(f.field[i], f.field_len[i]);
    if (f.nfields <= config::MAX_FIELDS) {
      EXPECT_EQ(fields, v.at("fields").s) << name_of(v);
    }
  }
}

TEST(Vectors, CommandVectorsGetTheSameAnswerAfterHello) {
  LOAD_SECTION(section, "commands");
  for (const Json& v : section.arr) {
    Rig rig;
    ASSERT_EQ(rig.command("HELLO 0"), "VER");
    uint32_t bad = rig.fw.rx_bad();
    std::string got = rig.command_raw(unhex(v.at("line_hex").s));
    std::string want = v.at("expect").s;
    if (want == "DROP") {
      EXPECT_EQ(got, "NONE") << name_of(v);
      EXPECT_EQ(rig.fw.rx_bad(), bad + 1) << name_of(v);
    } else {
      EXPECT_EQ(got, want) << name_of(v);
      EXPECT_EQ(rig.fw.rx_bad(), bad) << name_of(v);
    }
  }
}

TEST(Vectors, SessionVectorsGetTheSameAnswersAndExecuteTheSameCommands) {
  LOAD_SECTION(section, "sessions");
  std::map<std::string, std::vector<const Json*>> sessions;
  std::vector<std::string> order;
  for (const Json& v : section.arr) {
    const std::string& s = v.at("session").s;
    if (!sessions.count(s)) order.push_back(s);
    sessions[s].push_back(&v);
  }
  for (const auto& name : order) {
    auto steps = sessions[name];
    std::sort(steps.begin(), steps.end(),
              [](const Json* a, const Json* b) { return a->at("step").n < b->at("step").n; });
    Rig rig;  // just booted, no HELLO
    for (const Json* v : steps) {
      uint32_t before = rig.fw.executed();
      uint32_t bad = rig.fw.rx_bad();
      std::string got = rig.command_raw(unhex(v->at("line_hex").s));
      std::string want = v->at("expect").s;
      std::string where = name + " step " + std::to_string(v->at("step").n);
      if (want == "DROP") {
        EXPECT_EQ(got, "NONE") << where;
        EXPECT_EQ(rig.fw.rx_bad(), bad + 1) << where;
      } else {
        EXPECT_EQ(got, want) << where;
      }
      EXPECT_EQ(rig.fw.executed() - before, v->at("executed").b ? 1u : 0u) << where;
    }
  }
}

TEST(Vectors, StreamVectorsYieldTheSameFramesAndDrops) {
  LOAD_SECTION(section, "streams");
  for (const Json& v : section.arr) {
    LineReader r;
    Frame f;
    int valid = 0, dropped = 0;
    std::string verbs;
    for (char c : unhex(v.at("stream_hex").s)) {
      LineReader::Event e = r.feed(static_cast<uint8_t>(c), f);
      if (e == LineReader::FRAME) {
        verbs += (valid ? "," : "") + std::string(f.verb);
        ++valid;
      } else if (e == LineReader::DROPPED) {
        ++dropped;
      }
      ASSERT_LE(r.pending(), LineReader::CAPACITY);
    }
    EXPECT_EQ(valid, v.at("valid").n) << name_of(v);
    EXPECT_EQ(dropped, v.at("dropped").n) << name_of(v);
    EXPECT_EQ(verbs, v.at("verbs").s) << name_of(v);
  }
}

TEST(Vectors, TelemetryVectorsAreFramingValidLines) {
  // Their decoding is the host's job; here they only have to pass the shared framing.
  LOAD_SECTION(section, "telemetry");
  for (const Json& v : section.arr) {
    Frame f;
    EXPECT_EQ(check_line(unhex(v.at("line_hex").s), f), LineError::NONE) << name_of(v);
  }
}
