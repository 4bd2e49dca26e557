/* khepera-agent - the robot side of the Khepera IV link (protocol revision 2, or 1).
 *
 * A superset of K-Team's stock kh4server command set (same letters and replies where they
 * overlap), over TCP and/or a serial port, with the safety this project needs: a deadman
 * (wheels to zero when the owner is silent for --deadman-ms, or its connection closes), one
 * controller at a time with takeover, encoder set, and a streaming mode.
 * With --protocol 1 it speaks revision 1 instead (our first protocol, for the controllers
 * written for it): the same safety, other letters, no streaming (section "revision 1" below).
 * The protocol is documented in docs/agent-protocol.md.
 *
 * Written for this project against libkhepera's documented API (kb_khepera4.h); builds against
 * the real library (make cross) or the host fake in agent/fake (make).
 */
#define _POSIX_C_SOURCE 200809L
#define _DEFAULT_SOURCE 1

#include <khepera/khepera.h>

#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#define AG_PROTOCOL_REVISION 2 /* the default; --protocol 1 serves revision 1 */
#define AG_VERSION "2.1"
#define AG_MAX_LINE 128 /* bytes, terminator included */
#define AG_MAX_ARGS 16
#define AG_MAX_CONN 8    /* simultaneous connections (serial included) */
#define AG_OUT_CAP 65536 /* per-connection output buffer, bytes */
#define AG_SPEED_CLAMP 1500
#define AG_STREAM_ODO_MS 10
#define AG_STREAM_IR_MS 20
#define AG_STREAM_US_MS 100
#define AG_STREAM_MIN_MS 10
#define AG_STREAM_MAX_MS 10000

/* ------------------------------------------------------------------ options, logging */

static struct {
  int port;
  const char *bind_addr;
  int tcp;
  const char *serial;
  int baud;
  long deadman_ms;
  int us_mask;
  int verbose;
  int protocol; /* 2, or 1 (--protocol 1) */
} opt = {50007, "127.0.0.1", 1, NULL, 115200, 250, 31, 0, AG_PROTOCOL_REVISION};

static volatile sig_atomic_t quit_signal = 0;

static int64_t now_ms(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (int64_t)ts.tv_sec * 1000 + ts.tv_nsec / 1000000;
}

static int64_t t_start_ms;

static void logmsg(const char *level, const char *fmt, ...) {
  va_list ap;
  int64_t t = now_ms() - t_start_ms;
  fprintf(stderr, "khepera-agent %lld.%03lld %s: ", (long long)(t / 1000), (long long)(t % 1000),
          level);
  va_start(ap, fmt);
  vfprintf(stderr, fmt, ap);
  va_end(ap);
  fputc('\n', stderr);
  fflush(stderr);
}

/* ------------------------------------------------------------------ the board */

static knet_dev_t *dsPic;
static int board_mode = -1;      /* last mode set, -1 unknown */
static int cmd_l = 0, cmd_r = 0; /* last wheel speeds sent, units */
static int32_t enc_off_l = 0, enc_off_r = 0; /* added to the board's counters (Q) */

static int le16(const char *buf, int i) {
  return (int)((unsigned char)buf[2 * i] | ((unsigned)(unsigned char)buf[2 * i + 1] << 8));
}
static int le16s(const char *buf, int i) { return (int)(int16_t)(uint16_t)le16(buf, i); }

static int clampi(long v, int lo, int hi) { return v < lo ? lo : v > hi ? hi : (int)v; }

static int board_set_speed(int l, int r) {
  if (board_mode != kh4RegSpeed) {
    if (kh4_SetMode(kh4RegSpeed, dsPic) < 0) return -1;
    board_mode = kh4RegSpeed;
  }
  if (kh4_set_speed(l, r, dsPic) < 0) return -1;
  cmd_l = l;
  cmd_r = r;
  return 0;
}

/* Safety stop: wheels to zero, whatever the mode; retried by the caller's next tick on error. */
static int board_stop(void) {
  if (kh4_set_speed(0, 0, dsPic) < 0) return -1;
  cmd_l = cmd_r = 0;
  return 0;
}

static int board_encoders(int32_t *l, int32_t *r) {
  int a, b;
  if (kh4_get_position(&a, &b, dsPic) < 0) return -1;
  *l = (int32_t)((uint32_t)(int32_t)a + (uint32_t)enc_off_l); /* wraps like the counters */
  *r = (int32_t)((uint32_t)(int32_t)b + (uint32_t)enc_off_r);
  return 0;
}

/* ------------------------------------------------------------------ connections */

struct conn {
  int fd; /* -1: free slot */
  int serial;
  char name[64];
  char in[AG_MAX_LINE];
  int inlen;
  int overflow; /* the current line exceeded AG_MAX_LINE */
  int last_cr;  /* the previous byte was '\r' (so a following '\n' ends nothing) */
  char out[AG_OUT_CAP];
  size_t outlen;
  int extended; /* Y received: errors carry a reason */
  int doomed;   /* close after flushing what can be flushed */
  long odo_ms, ir_ms, us_ms; /* stream periods, 0 = off */
  int64_t next_odo, next_ir, next_us;
  unsigned long dropped; /* stream lines dropped on a full buffer */
};

static struct conn conns[AG_MAX_CONN];
static int owner = -1;            /* index into conns, -1 = nobody */
static int64_t owner_last_ms = 0; /* last valid command from the owner */
static int deadman_stopped = 0;   /* the deadman has stopped the wheels since the last D */
static int listen_fd = -1;
static int64_t serial_retry_ms = 0;

static void conn_flush(struct conn *c) {
  while (c->outlen > 0) {
    ssize_t n = write(c->fd, c->out, c->outlen);
    if (n > 0) {
      memmove(c->out, c->out + n, c->outlen - (size_t)n);
      c->outlen -= (size_t)n;
    } else if (n < 0 && errno == EINTR) {
      continue;
    } else {
      if (n < 0 && errno != EAGAIN && errno != EWOULDBLOCK) c->doomed = 1;
      return;
    }
  }
}

/* Queue one line (the "\r\n" is added; "\n" in revision 1). A reply that does not fit dooms the
 * connection (the peer does not read); a stream line that does not fit is dropped. */
static void conn_send(struct conn *c, int is_stream, const char *fmt, ...) {
  char line[512];
  va_list ap;
  int n;
  va_start(ap, fmt);
  n = vsnprintf(line, sizeof line - 2, fmt, ap);
  va_end(ap);
  if (n < 0) return;
  if ((size_t)n > sizeof line - 3) n = (int)(sizeof line - 3);
  if (opt.protocol != 1) line[n++] = '\r';
  line[n++] = '\n';
  if (c->outlen + (size_t)n > AG_OUT_CAP) {
    if (is_stream) {
      c->dropped++;
    } else {
      c->doomed = 1;
    }
    return;
  }
  memcpy(c->out + c->outlen, line, (size_t)n);
  c->outlen += (size_t)n;
}

static void reply_error(struct conn *c, const char *reason) {
  if (opt.protocol == 1)
    conn_send(c, 0, "z,%s", reason);
  else if (c->extended)
    conn_send(c, 0, "$,%s", reason);
  else
    conn_send(c, 0, "$");
}

static void conn_close(int i, const char *why) {
  struct conn *c = &conns[i];
  if (c->fd < 0) return;
  if (i == owner) {
    if (board_stop() < 0) logmsg("ERROR", "cannot stop the wheels (board call failed)");
    owner = -1;
    logmsg("WARNING", "owner %s gone (%s): wheels stopped, control free", c->name, why);
  } else if (opt.verbose) {
    logmsg("INFO", "%s closed (%s)", c->name, why);
  }
  close(c->fd);
  c->fd = -1;
  if (c->serial) serial_retry_ms = now_ms() + 500;
}

static int conn_add(int fd, int serial, const char *name) {
  int i;
  for (i = 0; i < AG_MAX_CONN; i++) {
    if (conns[i].fd < 0) {
      struct conn *c = &conns[i];
      memset(c, 0, sizeof *c);
      c->fd = fd;
      c->serial = serial;
      snprintf(c->name, sizeof c->name, "%s", name);
      return i;
    }
  }
  return -1;
}

/* ------------------------------------------------------------------ parsing */

/* Parse "L[,int]*" (line without terminator). Returns the number of arguments, or -1 when a
 * field is not an integer within 32 bits, the separator is wrong or there are too many. */
static int parse_args(const char *line, int len, long *args) {
  int n = 0, i = 1;
  if (len == 1) return 0;
  while (i < len) {
    long long v = 0;
    int neg = 0, digits = 0;
    if (line[i] != ',') return -1;
    i++;
    if (i < len && (line[i] == '+' || line[i] == '-')) {
      neg = line[i] == '-';
      i++;
    }
    while (i < len && line[i] >= '0' && line[i] <= '9') {
      if (++digits > 10) return -1;
      v = v * 10 + (line[i] - '0');
      i++;
    }
    if (digits == 0) return -1;
    if (neg) v = -v;
    if (v < INT32_MIN || v > INT32_MAX) return -1;
    if (n >= AG_MAX_ARGS) return -1;
    args[n++] = (long)v;
  }
  return n;
}

/* May connection i change the robot's state (D, I, Q, M)? Takes ownership when free or when
 * the owner has been silent past the deadman. */
static int may_command(int i, int64_t now) {
  if (owner == i) return 1;
  if (owner < 0) {
    owner = i;
    logmsg("INFO", "%s takes control (control was free)", conns[i].name);
    return 1;
  }
  if (now - owner_last_ms > opt.deadman_ms) {
    logmsg("WARNING", "%s takes control from %s (silent for %lld ms)", conns[i].name,
           conns[owner].name, (long long)(now - owner_last_ms));
    owner = i;
    return 1;
  }
  return 0;
}

static void stream_configure(struct conn *c, long odo, long ir, long us, int64_t now) {
  c->odo_ms = odo;
  c->ir_ms = ir;
  c->us_ms = us;
  c->next_odo = c->next_ir = c->next_us = now;
}

static int valid_period(long p) { return p == 0 || (p >= AG_STREAM_MIN_MS && p <= AG_STREAM_MAX_MS); }

/* The commands both revisions share. Each replies and returns 1 (done), 0 (refused), or -1 (the
 * board call failed, nothing replied yet: the caller answers hw_error). */
static int do_claim(int i) { /* C: wheels to zero, the sender owns them */
  if (owner != i && owner >= 0)
    logmsg("WARNING", "%s claims control from %s", conns[i].name, conns[owner].name);
  if (board_stop() < 0) return -1;
  owner = i;
  conn_send(&conns[i], 0, "c");
  return 1;
}

static int do_set_speed(int i, long l, long r, int64_t now) { /* D,l,r: wheel speeds, units */
  if (!may_command(i, now)) {
    reply_error(&conns[i], "not_owner");
    return 0;
  }
  l = clampi(l, -AG_SPEED_CLAMP, AG_SPEED_CLAMP);
  r = clampi(r, -AG_SPEED_CLAMP, AG_SPEED_CLAMP);
  if (board_set_speed((int)l, (int)r) < 0) return -1;
  deadman_stopped = 0;
  conn_send(&conns[i], 0, "d");
  return 1;
}

static int do_get_speed(int i) { /* E: measured wheel speeds, units */
  int l, r;
  if (kh4_get_speed(&l, &r, dsPic) < 0) return -1;
  conn_send(&conns[i], 0, "e,%d,%d", l, r);
  return 1;
}

/* "n" then the first `count` IR values (12: ring and ground; 8: the ring, revision 1). */
static int do_proximity(int i, int count) {
  char buf[64], out[16 * 12];
  int k, pos;
  memset(buf, 0, sizeof buf);
  if (kh4_proximity_ir(buf, dsPic) < 0) return -1;
  pos = snprintf(out, sizeof out, "n");
  for (k = 0; k < count; k++)
    pos += snprintf(out + pos, sizeof out - (size_t)pos, ",%d", le16(buf, k));
  conn_send(&conns[i], 0, "%s", out);
  return 1;
}

static double battery_mv(const char *buf) { return le16(buf + 10, 0) * 9.76; }

/* Answer one complete line (terminator removed). Returns 1 when it was a valid command. */
static int process_line(int i, const char *line, int len, int64_t now) {
  struct conn *c = &conns[i];
  long a[AG_MAX_ARGS];
  char buf[64];
  int n, k;
  char cmd;

  if (len == 0) {
    reply_error(c, "empty_line");
    return 0;
  }
  cmd = line[0];
  n = parse_args(line, len, a);
  if (!(cmd >= 'A' && cmd <= 'Z')) {
    reply_error(c, "unknown_command");
    return 0;
  }
  if (strchr("AFHJKLOPSTUXZ", cmd) != NULL) { /* stock kh4server letters not served here */
    reply_error(c, "unsupported");
    return 0;
  }
  if (strchr("BCDEGIMNQRVWY", cmd) == NULL) {
    reply_error(c, "unknown_command");
    return 0;
  }
  if (n < 0) {
    reply_error(c, "bad_args");
    return 0;
  }
  switch (cmd) {
  case 'B': /* firmware revision, as kh4server: b,<'A'+(rev>>4)>,<rev&15> */
    if (n != 0) break;
    memset(buf, 0, sizeof buf);
    if (kh4_revision(buf, dsPic) < 0) goto hw_error;
    conn_send(c, 0, "b,%c,%d", 'A' + (((unsigned char)buf[0]) >> 4), buf[0] & 0x0F);
    return 1;
  case 'C': /* claim control: wheels to zero, the sender owns them */
    if (n != 0) break;
    if ((k = do_claim(i)) < 0) goto hw_error;
    return k;
  case 'D': /* wheel speeds, units */
    if (n != 2) break;
    if ((k = do_set_speed(i, a[0], a[1], now)) < 0) goto hw_error;
    return k;
  case 'E':
    if (n != 0) break;
    if ((k = do_get_speed(i)) < 0) goto hw_error;
    return k;
  case 'G': {
    char out[8 * 12];
    int pos;
    if (n != 0) break;
    memset(buf, 0, sizeof buf);
    if (kh4_measure_us(buf, dsPic) < 0) goto hw_error;
    pos = snprintf(out, sizeof out, "g");
    for (k = 0; k < 5; k++) pos += snprintf(out + pos, sizeof out - (size_t)pos, ",%d", le16(buf, k));
    conn_send(c, 0, "%s", out);
    return 1;
  }
  case 'I':
  case 'Q': /* reset / set the encoder counters */
    if ((cmd == 'I' && n != 0) || (cmd == 'Q' && n != 2)) break;
    if (!may_command(i, now)) {
      reply_error(c, "not_owner");
      return 0;
    }
    if (kh4_ResetEncoders(dsPic) < 0) goto hw_error;
    enc_off_l = cmd == 'Q' ? (int32_t)a[0] : 0;
    enc_off_r = cmd == 'Q' ? (int32_t)a[1] : 0;
    conn_send(c, 0, "%s", cmd == 'Q' ? "q" : "i");
    return 1;
  case 'M': /* motors: stop and idle, as kh4server's initMot */
    if (n != 0) break;
    if (!may_command(i, now)) {
      reply_error(c, "not_owner");
      return 0;
    }
    if (board_stop() < 0 || kh4_SetMode(kh4RegIdle, dsPic) < 0) goto hw_error;
    board_mode = kh4RegIdle;
    conn_send(c, 0, "m");
    return 1;
  case 'N':
    if (n != 0) break;
    if ((k = do_proximity(i, 12)) < 0) goto hw_error;
    return k;
  case 'R': {
    int32_t l, r;
    if (n != 0) break;
    if (board_encoders(&l, &r) < 0) goto hw_error;
    conn_send(c, 0, "r,%ld,%ld", (long)l, (long)r);
    return 1;
  }
  case 'V': /* battery, as kh4server: V,k -> v,<value> */
    if (n != 1 || a[0] < 0 || a[0] > 7) break;
    memset(buf, 0, sizeof buf);
    if (kh4_battery_status(buf, dsPic) < 0) goto hw_error;
    switch (a[0]) {
    case 0: conn_send(c, 0, "v,%.0f", battery_mv(buf)); break;
    case 1: conn_send(c, 0, "v,%.0f", le16s(buf + 4, 0) * 0.07813); break;
    case 2: conn_send(c, 0, "v,%.0f", le16s(buf + 6, 0) * 0.07813); break;
    case 3: conn_send(c, 0, "v,%.0f", le16(buf + 1, 0) * 1.6); break;
    case 4: conn_send(c, 0, "v,%.1f", le16s(buf + 8, 0) * 0.003906); break;
    case 5: conn_send(c, 0, "v,%d", (unsigned char)buf[3]); break;
    case 6: {
      int ch = kh4_battery_charge(dsPic);
      if (ch < 0) goto hw_error;
      conn_send(c, 0, "v,%d", ch);
      break;
    }
    default: conn_send(c, 0, "v,%d", (unsigned char)buf[0]); break;
    }
    return 1;
  case 'W': /* streaming: W,0 off; W,1 defaults; W,1,odo_ms,ir_ms,us_ms */
    if (n == 1 && a[0] == 0) {
      stream_configure(c, 0, 0, 0, now);
    } else if (n == 1 && a[0] == 1) {
      stream_configure(c, AG_STREAM_ODO_MS, AG_STREAM_IR_MS, AG_STREAM_US_MS, now);
    } else if (n == 4 && a[0] == 1 && valid_period(a[1]) && valid_period(a[2]) &&
               valid_period(a[3])) {
      stream_configure(c, a[1], a[2], a[3], now);
    } else {
      break;
    }
    conn_send(c, 0, "w,%ld,%ld,%ld", c->odo_ms, c->ir_ms, c->us_ms);
    return 1;
  case 'Y': /* hello: protocol revision, deadman, whether the sender owns the wheels */
    if (n != 0) break;
    c->extended = 1;
    conn_send(c, 0, "y,%d,%ld,%d", AG_PROTOCOL_REVISION, opt.deadman_ms,
              owner == i ? 1 : owner < 0 ? 0 : -1);
    return 1;
  default:
    break;
  }
  reply_error(c, "bad_args");
  return 0;
hw_error:
  logmsg("ERROR", "board call failed for command %c", cmd);
  reply_error(c, "hw_error");
  return 0;
}

/* ------------------------------------------------------------------ revision 1 */

/* Revision 1 (--protocol 1), docs/agent-protocol.md "Revision 1": B C D E G H N V only, errors
 * z,<reason> (unknown_command, bad_args, line_too_long, hw_error, not_owner), replies end with
 * LF, a line ends with LF only (a CR before it is dropped); no streaming, no ultrasonic. The
 * ownership and the deadman are revision 2's, except that only D needs the ownership. */
static int process_line_rev1(int i, const char *line, int len, int64_t now) {
  struct conn *c = &conns[i];
  long a[AG_MAX_ARGS];
  char buf[64];
  int n, k;
  char cmd;

  if (len > 0 && line[len - 1] == '\r') len--; /* CR LF */
  if (len == 0) {
    reply_error(c, "bad_args");
    return 0;
  }
  cmd = line[0];
  if (!(cmd >= 'A' && cmd <= 'Z') || strchr("BCDEGHNV", cmd) == NULL) {
    reply_error(c, "unknown_command");
    return 0;
  }
  n = parse_args(line, len, a);
  switch (cmd) {
  case 'B': /* protocol revision, firmware byte */
    if (n != 0) break;
    memset(buf, 0, sizeof buf);
    if (kh4_revision(buf, dsPic) < 0) goto hw_error;
    conn_send(c, 0, "b,1,%d", (unsigned char)buf[0]);
    return 1;
  case 'C':
    if (n != 0) break;
    if ((k = do_claim(i)) < 0) goto hw_error;
    return k;
  case 'D':
    if (n != 2) break;
    if ((k = do_set_speed(i, a[0], a[1], now)) < 0) goto hw_error;
    return k;
  case 'E':
    if (n != 0) break;
    if ((k = do_get_speed(i)) < 0) goto hw_error;
    return k;
  case 'G': /* set the encoder counters (G,0,0 resets them) */
    if (n != 2) break;
    if (kh4_ResetEncoders(dsPic) < 0) goto hw_error;
    enc_off_l = (int32_t)a[0];
    enc_off_r = (int32_t)a[1];
    conn_send(c, 0, "g");
    return 1;
  case 'H': { /* encoder counters, pulses */
    int32_t l, r;
    if (n != 0) break;
    if (board_encoders(&l, &r) < 0) goto hw_error;
    conn_send(c, 0, "h,%ld,%ld", (long)l, (long)r);
    return 1;
  }
  case 'N': /* the 8 ring IR values */
    if (n != 0) break;
    if ((k = do_proximity(i, 8)) < 0) goto hw_error;
    return k;
  case 'V': { /* battery: mV, remaining capacity %, charger plugged */
    int ch;
    if (n != 0) break;
    memset(buf, 0, sizeof buf);
    if (kh4_battery_status(buf, dsPic) < 0 || (ch = kh4_battery_charge(dsPic)) < 0) goto hw_error;
    conn_send(c, 0, "v,%.0f,%d,%d", battery_mv(buf), (unsigned char)buf[3], ch);
    return 1;
  }
  default:
    break;
  }
  reply_error(c, "bad_args");
  return 0;
hw_error:
  logmsg("ERROR", "board call failed for command %c", cmd);
  reply_error(c, "hw_error");
  return 0;
}

static void feed(int i, const char *data, size_t len, int64_t now) {
  struct conn *c = &conns[i];
  int cr_ends = opt.protocol != 1; /* revision 2: CR, LF and CR LF end a line; revision 1: LF */
  size_t k;
  for (k = 0; k < len && conns[i].fd >= 0; k++) {
    char ch = data[k];
    if (cr_ends && ch == '\n' && c->last_cr) { /* the LF of a CR LF pair */
      c->last_cr = 0;
      continue;
    }
    c->last_cr = cr_ends && ch == '\r';
    if ((cr_ends && ch == '\r') || ch == '\n') {
      int valid;
      if (c->overflow) {
        reply_error(c, "line_too_long");
        valid = 0;
      } else if (opt.protocol == 1) {
        valid = process_line_rev1(i, c->in, c->inlen, now);
      } else {
        valid = process_line(i, c->in, c->inlen, now);
      }
      if (valid && owner == i) owner_last_ms = now;
      c->inlen = 0;
      c->overflow = 0;
    } else if (c->inlen < AG_MAX_LINE - 1) {
      c->in[c->inlen++] = ch;
    } else {
      c->overflow = 1;
    }
  }
}

/* ------------------------------------------------------------------ streaming */

/* The next due time of a stream: on the fixed schedule, unless this line went out more than
 * half a period late; then one period from now (no burst: lines are never closer than half a
 * period, and a late tick is not caught up). */
static int64_t next_due(int64_t due, long period, int64_t now) {
  int64_t next = due + period;
  return next - now < period / 2 ? now + period : next;
}

static void stream_tick(int64_t now) {
  int want_odo = 0, want_ir = 0, want_us = 0, i, k;
  int32_t el = 0, er = 0;
  int sl = 0, sr = 0, ok_odo = 0, ok_ir = 0, ok_us = 0;
  char ir[64], us[64];
  for (i = 0; i < AG_MAX_CONN; i++) {
    struct conn *c = &conns[i];
    if (c->fd < 0) continue;
    want_odo |= c->odo_ms > 0 && now >= c->next_odo;
    want_ir |= c->ir_ms > 0 && now >= c->next_ir;
    want_us |= c->us_ms > 0 && now >= c->next_us;
  }
  if (want_odo) ok_odo = board_encoders(&el, &er) == 0 && kh4_get_speed(&sl, &sr, dsPic) >= 0;
  if (want_ir) ok_ir = kh4_proximity_ir(ir, dsPic) >= 0;
  if (want_us) ok_us = kh4_measure_us(us, dsPic) >= 0;
  for (i = 0; i < AG_MAX_CONN; i++) {
    struct conn *c = &conns[i];
    char out[256];
    int pos;
    if (c->fd < 0) continue;
    if (c->odo_ms > 0 && now >= c->next_odo) {
      c->next_odo = next_due(c->next_odo, c->odo_ms, now);
      if (ok_odo)
        conn_send(c, 1, "@o,%lld,%ld,%ld,%d,%d", (long long)(now - t_start_ms), (long)el, (long)er,
                  sl, sr);
    }
    if (c->ir_ms > 0 && now >= c->next_ir) {
      c->next_ir = next_due(c->next_ir, c->ir_ms, now);
      if (ok_ir) {
        pos = snprintf(out, sizeof out, "@n,%lld", (long long)(now - t_start_ms));
        for (k = 0; k < 12; k++)
          pos += snprintf(out + pos, sizeof out - (size_t)pos, ",%d", le16(ir, k));
        conn_send(c, 1, "%s", out);
      }
    }
    if (c->us_ms > 0 && now >= c->next_us) {
      c->next_us = next_due(c->next_us, c->us_ms, now);
      if (ok_us) {
        pos = snprintf(out, sizeof out, "@g,%lld", (long long)(now - t_start_ms));
        for (k = 0; k < 5; k++)
          pos += snprintf(out + pos, sizeof out - (size_t)pos, ",%d", le16(us, k));
        conn_send(c, 1, "%s", out);
      }
    }
  }
}

/* ------------------------------------------------------------------ transports */

static int set_nonblock(int fd) {
  int fl = fcntl(fd, F_GETFL, 0);
  return fl < 0 ? -1 : fcntl(fd, F_SETFL, fl | O_NONBLOCK);
}

static speed_t baud_constant(int baud) {
  switch (baud) {
  case 9600: return B9600;
  case 19200: return B19200;
  case 38400: return B38400;
  case 57600: return B57600;
  case 115200: return B115200;
  case 230400: return B230400;
  default: return 0;
  }
}

static int serial_open(void) {
  struct termios t;
  speed_t sp = baud_constant(opt.baud);
  int fd = open(opt.serial, O_RDWR | O_NOCTTY | O_NONBLOCK);
  if (fd < 0) return -1;
  if (tcgetattr(fd, &t) == 0) { /* raw 8N1, no flow control, no echo */
    t.c_iflag &= ~(tcflag_t)(IGNBRK | BRKINT | PARMRK | ISTRIP | INLCR | IGNCR | ICRNL | IXON |
                             IXOFF | IXANY);
    t.c_oflag &= ~(tcflag_t)OPOST;
    t.c_lflag &= ~(tcflag_t)(ECHO | ECHONL | ICANON | ISIG | IEXTEN);
    t.c_cflag &= ~(tcflag_t)(CSIZE | PARENB | CSTOPB);
#ifdef CRTSCTS
    t.c_cflag &= ~(tcflag_t)CRTSCTS;
#endif
    t.c_cflag |= CS8 | CREAD | CLOCAL;
    t.c_cc[VMIN] = 1;
    t.c_cc[VTIME] = 0;
    cfsetispeed(&t, sp);
    cfsetospeed(&t, sp);
    if (tcsetattr(fd, TCSANOW, &t) != 0) logmsg("WARNING", "%s: tcsetattr failed", opt.serial);
  }
  if (conn_add(fd, 1, opt.serial) < 0) {
    close(fd);
    return -1;
  }
  logmsg("INFO", "serial %s open (%d 8N1)", opt.serial, opt.baud);
  return 0;
}

static int tcp_listen(void) {
  struct sockaddr_in a;
  socklen_t alen = sizeof a;
  int one = 1;
  int fd = socket(AF_INET, SOCK_STREAM, 0);
  if (fd < 0) return -1;
  setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
  memset(&a, 0, sizeof a);
  a.sin_family = AF_INET;
  a.sin_port = htons((uint16_t)opt.port);
  if (inet_pton(AF_INET, opt.bind_addr, &a.sin_addr) != 1) {
    logmsg("ERROR", "--bind %s: not an IPv4 address", opt.bind_addr);
    close(fd);
    return -1;
  }
  if (bind(fd, (struct sockaddr *)&a, sizeof a) != 0 || listen(fd, 8) != 0) {
    logmsg("ERROR", "cannot listen on %s:%d: %s", opt.bind_addr, opt.port, strerror(errno));
    close(fd);
    return -1;
  }
  set_nonblock(fd);
  if (getsockname(fd, (struct sockaddr *)&a, &alen) == 0) opt.port = ntohs(a.sin_port);
  return fd;
}

static void tcp_accept(void) {
  struct sockaddr_in a;
  socklen_t alen = sizeof a;
  char name[64], ip[INET_ADDRSTRLEN];
  int one = 1;
  int fd = accept(listen_fd, (struct sockaddr *)&a, &alen);
  if (fd < 0) return;
  set_nonblock(fd);
  setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
  inet_ntop(AF_INET, &a.sin_addr, ip, sizeof ip);
  snprintf(name, sizeof name, "tcp:%s:%d", ip, ntohs(a.sin_port));
  {
    int k, open_tcp = 0;
    for (k = 0; k < AG_MAX_CONN; k++) open_tcp += conns[k].fd >= 0 && !conns[k].serial;
    if (opt.serial != NULL && open_tcp >= AG_MAX_CONN - 1) { /* a slot stays for the serial port */
      logmsg("WARNING", "refusing %s: %d TCP connections open", name, open_tcp);
      close(fd);
      return;
    }
  }
  if (conn_add(fd, 0, name) < 0) {
    logmsg("WARNING", "refusing %s: %d connections open", name, AG_MAX_CONN);
    close(fd);
    return;
  }
  if (opt.verbose) logmsg("INFO", "%s connected", name);
}

/* ------------------------------------------------------------------ main loop */

static void on_signal(int sig) { quit_signal = sig; }

static void usage(FILE *f) {
  fprintf(f,
          "usage: khepera-agent [--port N] [--bind ADDR] [--no-tcp] [--serial DEV [--baud B]]\n"
          "                     [--deadman-ms MS] [--us-mask M] [--protocol 1|2] [--verbose]\n"
          "                     [--version]\n"
          "Khepera IV agent, protocol revision %d (a superset of K-Team's kh4server).\n"
          "  --port N         TCP port (default 50007; 0 = any free port, printed at start)\n"
          "  --bind ADDR      IPv4 address to listen on (default 127.0.0.1; 0.0.0.0 = all)\n"
          "  --no-tcp         no TCP listener (serial only)\n"
          "  --serial DEV     also serve the serial port DEV (raw 8N1, default 115200 baud)\n"
          "  --baud B         9600, 19200, 38400, 57600, 115200 or 230400\n"
          "  --deadman-ms MS  stop the wheels after MS ms without a valid command from the\n"
          "                   owner (default 250, 20..10000)\n"
          "  --us-mask M      ultrasonic sensors to activate, bit 0 = left 90 deg (default 31)\n"
          "  --protocol 1|2   protocol revision to serve (default 2; 1 = our first protocol,\n"
          "                   for the controllers written for it: no streaming, no ultrasonic)\n",
          AG_PROTOCOL_REVISION);
}

static int parse_long(const char *s, long lo, long hi, long *out) {
  char *end;
  long v;
  errno = 0;
  v = strtol(s, &end, 10);
  if (errno != 0 || end == s || *end != '\0' || v < lo || v > hi) return -1;
  *out = v;
  return 0;
}

static int parse_options(int argc, char **argv) {
  int k;
  long v;
  for (k = 1; k < argc; k++) {
    const char *o = argv[k];
    const char *val = k + 1 < argc ? argv[k + 1] : NULL;
    if (strcmp(o, "--help") == 0 || strcmp(o, "-h") == 0) {
      usage(stdout);
      exit(0);
    } else if (strcmp(o, "--version") == 0) {
      printf("khepera-agent %s (protocol revision %d; revision 1 with --protocol 1)\n", AG_VERSION,
             AG_PROTOCOL_REVISION);
      exit(0);
    } else if (strcmp(o, "--no-tcp") == 0) {
      opt.tcp = 0;
    } else if (strcmp(o, "--verbose") == 0) {
      opt.verbose = 1;
    } else if (val == NULL) {
      fprintf(stderr, "khepera-agent: unknown option or missing value: %s\n", o);
      return -1;
    } else if (strcmp(o, "--port") == 0) {
      if (parse_long(val, 0, 65535, &v) != 0) goto bad;
      opt.port = (int)v;
      k++;
    } else if (strcmp(o, "--bind") == 0) {
      opt.bind_addr = val;
      k++;
    } else if (strcmp(o, "--serial") == 0) {
      opt.serial = val;
      k++;
    } else if (strcmp(o, "--baud") == 0) {
      if (parse_long(val, 1, 4000000, &v) != 0 || baud_constant((int)v) == 0) goto bad;
      opt.baud = (int)v;
      k++;
    } else if (strcmp(o, "--deadman-ms") == 0) {
      if (parse_long(val, 20, 10000, &v) != 0) goto bad;
      opt.deadman_ms = v;
      k++;
    } else if (strcmp(o, "--protocol") == 0) {
      if (parse_long(val, 1, 2, &v) != 0) goto bad;
      opt.protocol = (int)v;
      k++;
    } else if (strcmp(o, "--us-mask") == 0) {
      if (parse_long(val, 0, 31, &v) != 0) goto bad;
      opt.us_mask = (int)v;
      k++;
    } else {
      fprintf(stderr, "khepera-agent: unknown option: %s\n", o);
      return -1;
    }
    continue;
  bad:
    fprintf(stderr, "khepera-agent: bad value for %s: %s\n", o, val);
    return -1;
  }
  if (!opt.tcp && opt.serial == NULL) {
    fprintf(stderr, "khepera-agent: --no-tcp needs --serial\n");
    return -1;
  }
  return 0;
}

int main(int argc, char **argv) {
  struct sigaction sa;
  int i, rc = 0;

  t_start_ms = now_ms();
  for (i = 0; i < AG_MAX_CONN; i++) conns[i].fd = -1;
  if (parse_options(argc, argv) != 0) {
    usage(stderr);
    return 2;
  }

  memset(&sa, 0, sizeof sa);
  sa.sa_handler = on_signal;
  sigemptyset(&sa.sa_mask);
  sigaction(SIGTERM, &sa, NULL);
  sigaction(SIGINT, &sa, NULL);
  sa.sa_handler = SIG_IGN;
  sigaction(SIGPIPE, &sa, NULL);

  if (kh4_init(0, NULL) != 0) {
    logmsg("ERROR", "kh4_init failed (libkhepera)");
    return 1;
  }
  dsPic = knet_open("Khepera4:dsPic", KNET_BUS_I2C, 0, NULL);
  if (dsPic == NULL) {
    logmsg("ERROR", "knet_open(Khepera4:dsPic) failed: no motor board");
    return 1;
  }
  if (board_set_speed(0, 0) < 0) {
    logmsg("ERROR", "cannot set the motor board to speed mode");
    return 1;
  }
  if (kh4_activate_us((char)opt.us_mask, dsPic) < 0)
    logmsg("WARNING", "kh4_activate_us failed (ultrasonic readings may be stale)");

  if (opt.tcp && (listen_fd = tcp_listen()) < 0) return 1;
  if (opt.serial != NULL && serial_open() < 0) {
    logmsg("ERROR", "cannot open serial port %s: %s", opt.serial, strerror(errno));
    return 1;
  }
  printf("khepera-agent ready: protocol %d, tcp %s:%d, serial %s, deadman %ld ms\n",
         opt.protocol, opt.tcp ? opt.bind_addr : "off", opt.tcp ? opt.port : 0,
         opt.serial ? opt.serial : "off", opt.deadman_ms);
  fflush(stdout);

  while (!quit_signal) {
    struct pollfd pfd[AG_MAX_CONN + 1];
    int idx[AG_MAX_CONN + 1];
    int np = 0, timeout;
    int64_t now = now_ms(), next = now + 100;

    /* deadman rule 1: the owner silent for deadman_ms stops the wheels */
    if (owner >= 0 && !deadman_stopped && now - owner_last_ms > opt.deadman_ms) {
      int moving = cmd_l != 0 || cmd_r != 0;
      if (board_stop() == 0) {
        deadman_stopped = 1;
        if (moving || opt.verbose)
          logmsg("WARNING", "deadman: no command from %s for %lld ms, wheels stopped",
                 conns[owner].name, (long long)(now - owner_last_ms));
      }
    }
    if (owner >= 0 && !deadman_stopped && owner_last_ms + opt.deadman_ms + 1 < next)
      next = owner_last_ms + opt.deadman_ms + 1;

    stream_tick(now);
    if (opt.serial != NULL && serial_retry_ms != 0 && now >= serial_retry_ms) {
      serial_retry_ms = serial_open() == 0 ? 0 : now + 500;
    }

    if (listen_fd >= 0) {
      pfd[np].fd = listen_fd;
      pfd[np].events = POLLIN;
      idx[np++] = -1;
    }
    for (i = 0; i < AG_MAX_CONN; i++) {
      struct conn *c = &conns[i];
      if (c->fd < 0) continue;
      if (c->outlen > 0) conn_flush(c);
      if (c->doomed) {
        conn_close(i, c->outlen > 0 ? "not reading its replies" : "write error");
        continue;
      }
      if (c->odo_ms > 0 && c->next_odo < next) next = c->next_odo;
      if (c->ir_ms > 0 && c->next_ir < next) next = c->next_ir;
      if (c->us_ms > 0 && c->next_us < next) next = c->next_us;
      pfd[np].fd = c->fd;
      pfd[np].events = (short)(POLLIN | (c->outlen > 0 ? POLLOUT : 0));
      idx[np++] = i;
    }
    if (serial_retry_ms != 0 && serial_retry_ms < next) next = serial_retry_ms;
    timeout = next > now ? (int)(next - now) : 0;
    if (poll(pfd, (nfds_t)np, timeout) < 0) {
      if (errno == EINTR) continue;
      logmsg("ERROR", "poll: %s", strerror(errno));
      rc = 1;
      break;
    }
    now = now_ms();
    for (i = 0; i < np; i++) {
      if (pfd[i].revents == 0) continue;
      if (idx[i] < 0) {
        tcp_accept();
        continue;
      }
      {
        int ci = idx[i];
        struct conn *c = &conns[ci];
        if (pfd[i].revents & (POLLIN | POLLHUP | POLLERR)) {
          char data[512];
          ssize_t n = read(c->fd, data, sizeof data);
          if (n > 0) {
            feed(ci, data, (size_t)n, now);
          } else if (n == 0 || (errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR)) {
            conn_close(ci, n == 0 ? "end of stream" : strerror(errno));
            continue;
          }
        }
        if (c->fd >= 0 && c->outlen > 0) conn_flush(c);
      }
    }
  }

  /* clean stop: wheels to zero, motors idle */
  if (kh4_set_speed(0, 0, dsPic) < 0 || kh4_SetMode(kh4RegIdle, dsPic) < 0) {
    logmsg("ERROR", "clean stop: board call failed");
    rc = 1;
  }
  for (i = 0; i < AG_MAX_CONN; i++)
    if (conns[i].fd >= 0) close(conns[i].fd);
  if (listen_fd >= 0) close(listen_fd);
  knet_close(dsPic);
  logmsg("INFO", "stopped (signal %d): wheels zero, motors idle", (int)quit_signal);
  return rc;
}
