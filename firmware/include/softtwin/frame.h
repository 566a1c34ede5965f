// Serial protocol v1 framing (protocol/serial/README.md): line assembly, frame checks and
// parsing of received lines, and formatting of sent frames. No heap, no stdio.
#ifndef SOFTTWIN_FRAME_H
#define SOFTTWIN_FRAME_H

#include <stddef.h>
#include <stdint.h>

#include "softtwin/config.h"

namespace softtwin {

// Why a line was dropped: the first failing check, in the README's order.
enum class LineError : uint8_t {
  NONE = 0,
  TOO_LONG,
  NON_PRINTABLE,
  NO_CHECKSUM,
  BAD_CHECKSUM_FORMAT,
  BAD_CHECKSUM,
  GRAMMAR,
};
const char* line_error_name(LineError e);

// A frame that passed every framing check. Fields point into the line's buffer and are
// valid until the next byte is fed to the reader that produced them.
struct Frame {
  char verb[6];                               // NUL-terminated, 2..5 upper-case letters
  uint16_t seq;
  uint8_t nfields;                            // real count (may exceed MAX_FIELDS)
  const char* field[config::MAX_FIELDS];
  uint8_t field_len[config::MAX_FIELDS];
};

// Checks one line. `content` is every byte before the LF (a CR just before it included);
// `len` may exceed the line limit (then TOO_LONG). On NONE, `out` holds the frame.
LineError parse_line(const char* content, size_t len, Frame& out);

// Assembles lines from a byte stream with a bounded buffer and resynchronises at each LF.
class LineReader {
 public:
  enum Event : uint8_t { NOTHING = 0, FRAME, DROPPED };

  LineReader() : len_(0), too_long_(false) {}
  // Feeds one byte; returns FRAME when it completed a valid frame (then `out` is set),
  // DROPPED when it completed a line that fails a check (`why` says which).
  Event feed(uint8_t byte, Frame& out, LineError* why = nullptr);
  // Bytes buffered for the line being received (for tests: never above the limit).
  uint8_t pending() const { return len_; }
  static constexpr uint8_t CAPACITY = config::LINE_MAX_BYTES - 1;  // all but the LF

 private:
  char buf_[CAPACITY];
  uint8_t len_;
  bool too_long_;
};

// Integer fields: int = "0" / ["-"] %x31-39 *DIGIT. SYNTAX when malformed; a well-formed
// value outside [lo, hi] gives RANGE however many digits it has.
enum class IntResult : uint8_t { OK = 0, SYNTAX, RANGE };
IntResult parse_int(const char* s, uint8_t len, int32_t lo, int32_t hi, int32_t& out);

// Builds one outgoing frame: verb, seq, fields, then "*CRC\n". A frame that would exceed the
// line limit is refused by finish() (returns 0) rather than cut.
class FrameWriter {
 public:
  FrameWriter() : len_(0), overflow_(false) { buf_[0] = 0; }
  void begin(const char* verb, uint16_t seq);
  FrameWriter& sp();                      // starts the next field
  FrameWriter& str(const char* s);
  FrameWriter& ch(char c);
  FrameWriter& u32(uint32_t v);
  FrameWriter& i32(int32_t v);
  FrameWriter& hex(uint16_t v);           // upper case, no leading zeros
  uint8_t finish();                       // total length including LF, 0 on overflow
  const char* data() const { return buf_; }
  uint8_t length() const { return len_; }

 private:
  static constexpr uint8_t BODY_MAX = config::LINE_MAX_BYTES - 6;  // "*XXXX\n"
  char buf_[config::LINE_MAX_BYTES + 1];
  uint8_t len_;
  bool overflow_;
};

}  // namespace softtwin

#endif
