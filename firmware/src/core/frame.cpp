#include "softtwin/frame.h"

#include <string.h>

#include "softtwin/crc16.h"

namespace softtwin {

const char* line_error_name(LineError e) {
  switch (e) {
    case LineError::NONE: return "NONE";
    case LineError::TOO_LONG: return "TOO_LONG";
    case LineError::NON_PRINTABLE: return "NON_PRINTABLE";
    case LineError::NO_CHECKSUM: return "NO_CHECKSUM";
    case LineError::BAD_CHECKSUM_FORMAT: return "BAD_CHECKSUM_FORMAT";
    case LineError::BAD_CHECKSUM: return "BAD_CHECKSUM";
    case LineError::GRAMMAR: return "GRAMMAR";
  }
  return "?";
}

namespace {

bool is_upper(char c) { return c >= 'A' && c <= 'Z'; }
bool is_digit(char c) { return c >= '0' && c <= '9'; }
bool is_hex_upper(char c) { return is_digit(c) || (c >= 'A' && c <= 'F'); }
uint8_t hex_value(char c) { return static_cast<uint8_t>(is_digit(c) ? c - '0' : c - 'A' + 10); }

// body = verb SP seq *( SP field ); `body` is printable and has no '*' checked yet.
LineError parse_body(const char* body, size_t len, Frame& out) {
  size_t i = 0;
  while (i < len && is_upper(body[i])) ++i;
  if (i < 2 || i > 5) return LineError::GRAMMAR;
  memcpy(out.verb, body, i);
  out.verb[i] = 0;
  if (i == len || body[i] != ' ') return LineError::GRAMMAR;
  ++i;
  size_t start = i;
  uint32_t seq = 0;
  while (i < len && is_digit(body[i])) {
    seq = seq * 10 + static_cast<uint32_t>(body[i] - '0');
    ++i;
    if (i - start > 5) return LineError::GRAMMAR;
  }
  size_t digits = i - start;
  if (digits == 0 || (digits > 1 && body[start] == '0') || seq > 0xFFFFu) {
    return LineError::GRAMMAR;
  }
  out.seq = static_cast<uint16_t>(seq);
  out.nfields = 0;
  while (i < len) {
    if (body[i] != ' ') return LineError::GRAMMAR;  // e.g. "12x" as a seq
    ++i;
    start = i;
    while (i < len && body[i] != ' ') {
      if (body[i] == '*') return LineError::GRAMMAR;
      ++i;
    }
    size_t flen = i - start;
    if (flen == 0 || flen > config::FIELD_MAX_CHARS) return LineError::GRAMMAR;
    if (out.nfields < config::MAX_FIELDS) {
      out.field[out.nfields] = body + start;
      out.field_len[out.nfields] = static_cast<uint8_t>(flen);
    }
    if (out.nfields < 0xFF) ++out.nfields;
  }
  return LineError::NONE;
}

}  // namespace

LineError parse_line(const char* content, size_t len, Frame& out) {
  if (len + 1 > config::LINE_MAX_BYTES) return LineError::TOO_LONG;
  if (len > 0 && content[len - 1] == '\r') --len;  // tolerated before the LF
  for (size_t i = 0; i < len; ++i) {
    uint8_t c = static_cast<uint8_t>(content[i]);
    if (c < 0x20 || c > 0x7E) return LineError::NON_PRINTABLE;
  }
  size_t star = len;
  for (size_t i = len; i-- > 0;) {
    if (content[i] == '*') {
      star = i;
      break;
    }
  }
  if (star == len) return LineError::NO_CHECKSUM;
  if (len - star - 1 != 4) return LineError::BAD_CHECKSUM_FORMAT;
  uint16_t want = 0;
  for (size_t i = star + 1; i < len; ++i) {
    if (!is_hex_upper(content[i])) return LineError::BAD_CHECKSUM_FORMAT;
    want = static_cast<uint16_t>((want << 4) | hex_value(content[i]));
  }
  if (crc16(content, star) != want) return LineError::BAD_CHECKSUM;
  return parse_body(content, star, out);
}

LineReader::Event LineReader::feed(uint8_t byte, Frame& out, LineError* why) {
  if (byte != '\n') {
    if (len_ < CAPACITY) {
      buf_[len_++] = static_cast<char>(byte);
    } else {
      too_long_ = true;  // keep discarding until the LF: the line is dropped whole
    }
    return NOTHING;
  }
  LineError e = too_long_ ? LineError::TOO_LONG : parse_line(buf_, len_, out);
  len_ = 0;
  too_long_ = false;
  if (why) *why = e;
  return e == LineError::NONE ? FRAME : DROPPED;
}

IntResult parse_int(const char* s, uint8_t len, int32_t lo, int32_t hi, int32_t& out) {
  uint8_t i = 0;
  bool negative = false;
  if (len > 0 && s[0] == '-') {
    negative = true;
    i = 1;
  }
  if (i >= len) return IntResult::SYNTAX;
  if (s[i] == '0' && (len - i > 1 || negative)) return IntResult::SYNTAX;  // "07", "-0"
  // Saturate at 10^9: beyond every field's range, and no int32 overflow on the way.
  int32_t magnitude = 0;
  for (; i < len; ++i) {
    if (!is_digit(s[i])) return IntResult::SYNTAX;
    magnitude = magnitude <= 99999999L ? magnitude * 10 + (s[i] - '0') : 1000000000L;
  }
  int32_t v = negative ? -magnitude : magnitude;
  if (v < lo || v > hi) return IntResult::RANGE;
  out = v;
  return IntResult::OK;
}

void FrameWriter::begin(const char* verb, uint16_t seq) {
  len_ = 0;
  overflow_ = false;
  str(verb);
  sp();
  u32(seq);
}

FrameWriter& FrameWriter::ch(char c) {
  if (len_ < BODY_MAX) {
    buf_[len_++] = c;
  } else {
    overflow_ = true;
  }
  return *this;
}

FrameWriter& FrameWriter::sp() { return ch(' '); }

FrameWriter& FrameWriter::str(const char* s) {
  while (*s) ch(*s++);
  return *this;
}

FrameWriter& FrameWriter::u32(uint32_t v) {
  char tmp[10];
  uint8_t n = 0;
  do {
    tmp[n++] = static_cast<char>('0' + v % 10);
    v /= 10;
  } while (v);
  while (n) ch(tmp[--n]);
  return *this;
}

FrameWriter& FrameWriter::i32(int32_t v) {
  if (v < 0) {
    ch('-');
    return u32(static_cast<uint32_t>(-(v + 1)) + 1u);  // no overflow at INT32_MIN
  }
  return u32(static_cast<uint32_t>(v));
}

FrameWriter& FrameWriter::hex(uint16_t v) {
  static const char digits[] = "0123456789ABCDEF";
  bool started = false;
  for (int8_t shift = 12; shift >= 0; shift -= 4) {
    uint8_t d = static_cast<uint8_t>((v >> shift) & 0xF);
    if (d || started || shift == 0) {
      ch(digits[d]);
      started = true;
    }
  }
  return *this;
}

uint8_t FrameWriter::finish() {
  if (overflow_) return 0;
  uint16_t crc = crc16(buf_, len_);
  static const char digits[] = "0123456789ABCDEF";
  buf_[len_++] = '*';
  for (int8_t shift = 12; shift >= 0; shift -= 4) buf_[len_++] = digits[(crc >> shift) & 0xF];
  buf_[len_++] = '\n';
  buf_[len_] = 0;
  return len_;
}

}  // namespace softtwin
