/*
 * softtwin_sim: runs the firmware ELF in simavr (ATmega2560, 16 MHz) with USART0 bridged to a
 * pseudo-terminal, in (about) real time. Nothing is attached to the I2C bus, which is how the
 * firmware's sensor-fault handling is exercised.
 *
 *   softtwin_sim [--speed F] [--timeout S] [--trace FILE] [--wait-stdin] firmware.elf
 *
 * Prints "PTY <path>" on stdout once the pty exists (with --wait-stdin it then waits for a
 * line on stdin, so a client can open the pty before the firmware's first byte), then runs
 * until SIGINT/SIGTERM, until the firmware stops, or for --timeout seconds of wall time. --speed 1 (default) is real time,
 * 0 is as fast as possible. SIGUSR1 presses the emergency-stop button (pin 2 = PE4 low),
 * SIGUSR2 releases it. --trace writes "<sim_us> <event>" lines: "rx_lf" when a host LF byte
 * enters the UART, "valves <hex>" when the valve outputs (PA0..7, PC7..4) change, and once a
 * second "loop n=<count> mean_us=<m> max_us=<M>": the main loop's period, timed between
 * executions of WDR (the firmware resets the AVR watchdog once per loop iteration).
 *
 * The pty bridge honours the UART's flow control: bytes for the AVR are only raised while the
 * UART has said XON (room in its input FIFO) and are held back after XOFF, so none are lost.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <pty.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_irq.h"

#define RING 8192

typedef struct {
  uint8_t b[RING];
  size_t head, tail; /* head: next write, tail: next read */
} ring_t;

static size_t ring_len(const ring_t *r) { return (r->head - r->tail) % RING; }
static int ring_put(ring_t *r, uint8_t c) {
  if (ring_len(r) == RING - 1) return 0;
  r->b[r->head] = c;
  r->head = (r->head + 1) % RING;
  return 1;
}
static uint8_t ring_get(ring_t *r) {
  uint8_t c = r->b[r->tail];
  r->tail = (r->tail + 1) % RING;
  return c;
}

static avr_t *avr;
static avr_irq_t *uart_in;
static ring_t to_avr, from_avr;
static int xon;
static volatile sig_atomic_t running = 1, estop_request = -1;
static FILE *trace;
static uint8_t port_a, port_c, last_valves_a = 0xFF, last_valves_c = 0xFF;

/* Loop-period statistics from WDR executions (after the boot sequence). */
static uint64_t loop_count, last_wdr_cycle;
static uint64_t loop_sum_cycles, loop_max_cycles;

static double sim_us(void) { return (double)avr->cycle * 1e6 / avr->frequency; }

/* Raise queued host bytes into the UART while it has room. */
static void feed_uart(void) {
  while (xon && ring_len(&to_avr)) {
    uint8_t c = ring_get(&to_avr);
    if (trace && c == '\n') fprintf(trace, "%.0f rx_lf\n", sim_us());
    avr_raise_irq(uart_in, c); /* may call xoff_hook re-entrantly */
  }
}

static void out_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  if (!ring_put(&from_avr, (uint8_t)value)) fprintf(stderr, "softtwin_sim: output overflow\n");
}

static void xon_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)value;
  (void)param;
  xon = 1;
  feed_uart();
}

static void xoff_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  if (value) xon = 0;
}

static void valves_changed(void) {
  uint8_t a = port_a, c = port_c & 0xF0;
  if (a == last_valves_a && c == last_valves_c) return;
  last_valves_a = a;
  last_valves_c = c;
  if (trace) fprintf(trace, "%.0f valves %02X%02X\n", sim_us(), a, c);
}

static void port_a_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  port_a = (uint8_t)value;
  valves_changed();
}

static void port_c_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  port_c = (uint8_t)value;
  valves_changed();
}

static void on_signal(int sig) {
  if (sig == SIGUSR1) estop_request = 1;
  else if (sig == SIGUSR2) estop_request = 0;
  else running = 0;
}

static double wall_us(const struct timespec *t0) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (t.tv_sec - t0->tv_sec) * 1e6 + (t.tv_nsec - t0->tv_nsec) / 1e3;
}

static void usage(void) {
  fprintf(stderr, "usage: softtwin_sim [--speed F] [--timeout S] [--trace FILE] firmware.elf\n");
  exit(2);
}

int main(int argc, char **argv) {
  double speed = 1.0, timeout_s = 0;
  int wait_stdin = 0;
  const char *elf = NULL, *trace_path = NULL;
  for (int i = 1; i < argc; ++i) {
    if (!strcmp(argv[i], "--speed") && i + 1 < argc) speed = atof(argv[++i]);
    else if (!strcmp(argv[i], "--timeout") && i + 1 < argc) timeout_s = atof(argv[++i]);
    else if (!strcmp(argv[i], "--trace") && i + 1 < argc) trace_path = argv[++i];
    else if (!strcmp(argv[i], "--wait-stdin")) wait_stdin = 1;
    else if (argv[i][0] == '-') usage();
    else elf = argv[i];
  }
  if (!elf) usage();
  /* stdout carries only the PTY line: simavr's own messages go to stderr. */
  FILE *control = fdopen(dup(1), "w");
  dup2(2, 1);

  elf_firmware_t fw;
  memset(&fw, 0, sizeof fw);
  if (elf_read_firmware(elf, &fw) != 0) {
    fprintf(stderr, "softtwin_sim: cannot read %s\n", elf);
    return 1;
  }
  if (!fw.mmcu[0]) strcpy(fw.mmcu, "atmega2560");  /* avr-gcc ELFs carry no .mmcu section */
  if (!fw.frequency) fw.frequency = 16000000;
  avr = avr_make_mcu_by_name(fw.mmcu);
  if (!avr) {
    fprintf(stderr, "softtwin_sim: simavr does not know %s\n", fw.mmcu);
    return 1;
  }
  avr_init(avr);
  avr_load_firmware(avr, &fw);
  avr->frequency = fw.frequency;

  if (trace_path) {
    trace = fopen(trace_path, "w");
    if (!trace) {
      perror(trace_path);
      return 1;
    }
    setvbuf(trace, NULL, _IOLBF, 0);
  }

  /* UART0: no console echo, no polling sleeps; our own bridge with flow control. */
  uint32_t flags = 0;
  avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
  flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
  avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
  uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), out_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), xon_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), xoff_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('A'), IOPORT_IRQ_PIN_ALL), port_a_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), IOPORT_IRQ_PIN_ALL), port_c_hook, NULL);

  /* The e-stop input has the AVR's pull-up: drive it high (released) from outside. */
  avr_irq_t *estop_pin = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('E'), IOPORT_IRQ_PIN0 + 4);
  avr_raise_irq(estop_pin, 1);

  int master, slave;
  char name[256];
  if (openpty(&master, &slave, name, NULL, NULL) < 0) {
    perror("openpty");
    return 1;
  }
  struct termios tio;
  tcgetattr(slave, &tio);
  cfmakeraw(&tio); /* no echo, no CR/LF translation: the bytes go through untouched */
  tcsetattr(slave, TCSANOW, &tio);
  /* The slave stays open here, so a client closing its end never hangs the pty up. */
  fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK);
  fprintf(control, "PTY %s\n", name);
  fclose(control);
  if (wait_stdin) {
    char go[64];
    if (!fgets(go, sizeof go, stdin)) return 0;
  }

  struct sigaction sa;
  memset(&sa, 0, sizeof sa);
  sa.sa_handler = on_signal;
  sigaction(SIGINT, &sa, NULL);
  sigaction(SIGTERM, &sa, NULL);
  sigaction(SIGUSR1, &sa, NULL);
  sigaction(SIGUSR2, &sa, NULL);
  signal(SIGPIPE, SIG_IGN);

  struct timespec t0;
  clock_gettime(CLOCK_MONOTONIC, &t0);
  int state = cpu_Running;
  uint64_t next_stats = avr->frequency;
  const uint64_t boot_cycles = avr->frequency / 2; /* sensor bring-up also runs WDR */
  while (running) {
    /* ~0.25 ms of AVR time per slice: the pty is served often enough for 115200 baud. */
    uint64_t until = avr->cycle + avr->frequency / 4000;
    while (avr->cycle < until) {
      state = avr_run(avr);
      if (state == cpu_Done || state == cpu_Crashed) goto done;
      uint32_t pc = avr->pc;
      if (pc + 1 < avr->flashend && (avr->flash[pc] | avr->flash[pc + 1] << 8) == 0x95A8) {
        if (last_wdr_cycle && avr->cycle > boot_cycles) {
          uint64_t d = avr->cycle - last_wdr_cycle;
          loop_sum_cycles += d;
          if (d > loop_max_cycles) loop_max_cycles = d;
          ++loop_count;
        }
        last_wdr_cycle = avr->cycle;
      }
    }
    if (trace && avr->cycle >= next_stats) {
      next_stats += avr->frequency;
      if (loop_count)
        fprintf(trace, "%.0f loop n=%llu mean_us=%.1f max_us=%.1f\n", sim_us(),
                (unsigned long long)loop_count, loop_sum_cycles * 1e6 / avr->frequency / loop_count,
                loop_max_cycles * 1e6 / avr->frequency);
    }
    if (estop_request >= 0) {
      avr_raise_irq(estop_pin, estop_request ? 0 : 1);
      estop_request = -1;
    }
    uint8_t buf[512];
    ssize_t n = read(master, buf, sizeof buf);
    for (ssize_t i = 0; i < n; ++i) {
      if (!ring_put(&to_avr, buf[i])) fprintf(stderr, "softtwin_sim: input overflow\n");
    }
    feed_uart();
    while (ring_len(&from_avr)) {
      size_t len = 0;
      while (ring_len(&from_avr) && len < sizeof buf) buf[len++] = ring_get(&from_avr);
      ssize_t w = write(master, buf, len);
      if (w < (ssize_t)len) {
        /* Nobody reads fast enough: keep what did not fit for the next slice. */
        size_t keep = w < 0 ? len : len - (size_t)w;
        from_avr.tail = (from_avr.tail + RING - keep) % RING;  /* the bytes are still there */
        break;
      }
    }
    double wall = wall_us(&t0);
    if (timeout_s > 0 && wall > timeout_s * 1e6) break;
    if (speed > 0) {
      double ahead = sim_us() / speed - wall;
      if (ahead > 200) usleep((useconds_t)ahead);
    }
  }
done:
  if (state == cpu_Crashed) fprintf(stderr, "softtwin_sim: the AVR crashed at pc=0x%x\n", avr->pc);
  if (trace) fclose(trace);
  return state == cpu_Crashed ? 1 : 0;
}
