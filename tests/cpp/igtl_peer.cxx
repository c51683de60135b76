// igtl_peer: an OpenIGTLink peer built on the reference C++ library (libOpenIGTLink), used by
// trackloop's interop tests (tests/hardware/test_igtl_cpp.py, tests/hardware/test_interop_lab.py).
//
// Everything that the library can do is done by the library: packing and unpacking of the
// header, of TRANSFORM / STATUS / STRING / query bodies, the CRC-64 (crc64() from igtl_util.h
// and MessageBase::Unpack(1)), the client socket. Debian's libopenigtlink is 1.11, which only
// knows header version 1 (its Unpack() leaves a version 2 header unparsed). For version 2 the
// peer adds the extended header and the metadata (OpenIGTLink 3 layout: ext header size 12,
// metadata header size 2 + 8 n, metadata size, message id; entries and key/value bytes in key
// order) around a content packed by the library, with the library's igtl_header byte-order
// conversion and crc64(); on receipt it checks the CRC with crc64(), takes them off again and
// hands the content to the library as a version 1 message.
//
// The listening socket of `receive` is made here (POSIX), bound to the given address only:
// igtl::ServerSocket binds every interface, and the tests listen on 127.0.0.1 alone. `read` uses
// the library's ClientSocket (connect, send, Receive with its receive timeout).
//
// Modes (all values on the command line; numbers in decimal):
//   pack-transform DEVICE SEC FRAC V0..V11          hex of a v1 TRANSFORM packed by the library
//                                                   (V0..V11: rows 0-2 of the 4x4, row-major)
//   pack-status DEVICE SEC FRAC CODE SUBCODE ERRORNAME MESSAGE
//   pack-string DEVICE SEC FRAC ENCODING TEXT
//   pack-query TYPE DEVICE SEC FRAC                 TYPE: GET_STATUS, GET_TRANS or STP_TDATA
//   send-transform HOST PORT DEVICE VERSION COUNT SEC FRAC V0..V11 [KEY=VALUE ...]
//                                                   connect, send COUNT TRANSFORMs (message i
//                                                   has timestamp fraction FRAC + i and, in v2,
//                                                   message id i), then close
//   receive HOST PORT N TIMEOUT_MS [DEVICE V0..V11]  listen on HOST:PORT (0: any free port),
//                                                   print {"listening": port}, accept one
//                                                   client, (with DEVICE: send it one v1
//                                                   TRANSFORM DEVICE of V0..V11, e.g. a robot's
//                                                   CURRENT_POSITION), print one JSON line per
//                                                   message for N messages, exit
//   read HOST PORT N TIMEOUT_MS [QUERY_VERSION [QUERY_DEVICE]]
//                                                   connect to HOST:PORT as a client (the
//                                                   library's ClientSocket), (with
//                                                   QUERY_VERSION 1 or 2: first send a
//                                                   GET_STATUS QUERY_DEVICE, default "", of that
//                                                   header version), print one JSON line per
//                                                   message for N messages, close, exit
// Exit status: 0 done, 1 runtime failure (message on stderr), 2 usage error.

#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <functional>
#include <map>
#include <string>
#include <vector>

#include "igtlClientSocket.h"
#include "igtlMessageBase.h"
#include "igtlMessageHeader.h"
#include "igtlStatusMessage.h"
#include "igtlStringMessage.h"
#include "igtlTrackingDataMessage.h"
#include "igtlTransformMessage.h"
#include "igtl_header.h"
#include "igtl_util.h"

namespace {

const int kHeaderSize = IGTL_HEADER_SIZE;  // 58
const int kExtHeaderSize = 12;

[[noreturn]] void fail(const std::string& what) {
  std::fprintf(stderr, "igtl_peer: %s\n", what.c_str());
  std::exit(1);
}

[[noreturn]] void usage(const std::string& what) {
  std::fprintf(stderr, "igtl_peer: usage error: %s (see the comment at the top of igtl_peer.cxx)\n",
               what.c_str());
  std::exit(2);
}

unsigned long long to_ull(const char* s) {
  char* end = nullptr;
  errno = 0;
  unsigned long long v = std::strtoull(s, &end, 10);
  if (errno != 0 || end == s || *end != '\0') usage(std::string("not an unsigned integer: ") + s);
  return v;
}

long long to_ll(const char* s) {
  char* end = nullptr;
  errno = 0;
  long long v = std::strtoll(s, &end, 10);
  if (errno != 0 || end == s || *end != '\0') usage(std::string("not an integer: ") + s);
  return v;
}

float to_float(const char* s) {
  char* end = nullptr;
  float v = std::strtof(s, &end);
  if (end == s || *end != '\0') usage(std::string("not a number: ") + s);
  return v;
}

std::string hex(const void* data, int size) {
  static const char* digits = "0123456789abcdef";
  const unsigned char* p = static_cast<const unsigned char*>(data);
  std::string out;
  out.reserve(2 * size);
  for (int i = 0; i < size; ++i) {
    out.push_back(digits[p[i] >> 4]);
    out.push_back(digits[p[i] & 15]);
  }
  return out;
}

std::string json_string(const std::string& s) {
  std::string out = "\"";
  for (unsigned char c : s) {
    if (c == '"' || c == '\\') {
      out.push_back('\\');
      out.push_back(static_cast<char>(c));
    } else if (c < 0x20) {
      char buf[8];
      std::snprintf(buf, sizeof buf, "\\u%04x", c);
      out += buf;
    } else {
      out.push_back(static_cast<char>(c));
    }
  }
  return out + "\"";
}

std::string json_float(float v) {
  if (std::isnan(v)) return "NaN";
  if (std::isinf(v)) return v > 0 ? "Infinity" : "-Infinity";
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.9g", static_cast<double>(v));  // exact for float32
  return buf;
}

void put_be16(unsigned char* p, unsigned v) {
  p[0] = static_cast<unsigned char>(v >> 8);
  p[1] = static_cast<unsigned char>(v);
}

void put_be32(unsigned char* p, unsigned long v) {
  for (int i = 0; i < 4; ++i) p[i] = static_cast<unsigned char>(v >> (24 - 8 * i));
}

unsigned get_be16(const unsigned char* p) { return (p[0] << 8) | p[1]; }

unsigned long get_be32(const unsigned char* p) {
  return (static_cast<unsigned long>(p[0]) << 24) | (p[1] << 16) | (p[2] << 8) | p[3];
}

void set_matrix(igtl::TransformMessage* msg, char** values) {
  igtl::Matrix4x4 m;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 4; ++j) m[i][j] = to_float(values[4 * i + j]);
  m[3][0] = m[3][1] = m[3][2] = 0.0f;
  m[3][3] = 1.0f;
  msg->SetMatrix(m);
}

// The wire bytes of a packed v1 library message, turned into header version 2: extended header
// + the library's content + metadata, a new body size and the library's CRC-64 of the new body.
std::vector<unsigned char> to_v2(igtl::MessageBase* msg, const std::map<std::string, std::string>& meta,
                                 unsigned long message_id) {
  const unsigned char* packed = static_cast<const unsigned char*>(msg->GetPackPointer());
  const unsigned char* content = static_cast<const unsigned char*>(msg->GetPackBodyPointer());
  const int content_size = msg->GetPackBodySize();

  std::vector<unsigned char> mheader(2 + 8 * meta.size());
  std::vector<unsigned char> mdata;
  put_be16(&mheader[0], static_cast<unsigned>(meta.size()));
  size_t i = 0;
  for (const auto& kv : meta) {  // std::map: key order, as OpenIGTLink 3 packs them
    unsigned char* e = &mheader[2 + 8 * i];
    put_be16(e, static_cast<unsigned>(kv.first.size()));
    put_be16(e + 2, 3);  // US-ASCII (the tests' values are ASCII)
    put_be32(e + 4, kv.second.size());
    mdata.insert(mdata.end(), kv.first.begin(), kv.first.end());
    mdata.insert(mdata.end(), kv.second.begin(), kv.second.end());
    ++i;
  }

  std::vector<unsigned char> body(kExtHeaderSize);
  put_be16(&body[0], kExtHeaderSize);
  put_be16(&body[2], static_cast<unsigned>(mheader.size()));
  put_be32(&body[4], mdata.size());
  put_be32(&body[8], message_id);
  body.insert(body.end(), content, content + content_size);
  body.insert(body.end(), mheader.begin(), mheader.end());
  body.insert(body.end(), mdata.begin(), mdata.end());

  igtl_header h;
  std::memcpy(&h, packed, kHeaderSize);
  igtl_header_convert_byte_order(&h);  // network -> host
  h.version = 2;
  h.body_size = body.size();
  h.crc = crc64(body.data(), body.size(), 0ULL);
  igtl_header_convert_byte_order(&h);  // host -> network

  std::vector<unsigned char> out(kHeaderSize);
  std::memcpy(out.data(), &h, kHeaderSize);
  out.insert(out.end(), body.begin(), body.end());
  return out;
}

int cmd_pack(int argc, char** argv) {
  const std::string mode = argv[1];
  igtl::MessageBase::Pointer msg;
  if (mode == "pack-transform") {
    if (argc != 17) usage("pack-transform DEVICE SEC FRAC V0..V11");
    igtl::TransformMessage::Pointer t = igtl::TransformMessage::New();
    set_matrix(t, argv + 5);
    msg = t;
  } else if (mode == "pack-status") {
    if (argc != 9) usage("pack-status DEVICE SEC FRAC CODE SUBCODE ERRORNAME MESSAGE");
    igtl::StatusMessage::Pointer s = igtl::StatusMessage::New();
    s->SetCode(static_cast<int>(to_ull(argv[5])));
    s->SetSubCode(to_ll(argv[6]));
    s->SetErrorName(argv[7]);
    s->SetStatusString(argv[8]);
    msg = s;
  } else if (mode == "pack-string") {
    if (argc != 7) usage("pack-string DEVICE SEC FRAC ENCODING TEXT");
    igtl::StringMessage::Pointer s = igtl::StringMessage::New();
    s->SetEncoding(static_cast<igtlUint16>(to_ull(argv[5])));
    s->SetString(argv[6]);
    msg = s;
  } else {  // pack-query TYPE DEVICE SEC FRAC: the arguments are shifted by one
    if (argc != 6) usage("pack-query TYPE DEVICE SEC FRAC");
    const std::string type = argv[2];
    if (type == "GET_STATUS") msg = igtl::GetStatusMessage::New();
    else if (type == "GET_TRANS") msg = igtl::GetTransformMessage::New();
    else if (type == "STP_TDATA") msg = igtl::StopTrackingDataMessage::New();
    else usage("pack-query TYPE must be GET_STATUS, GET_TRANS or STP_TDATA");
    argv += 1;
  }
  msg->SetDeviceName(argv[2]);
  msg->SetTimeStamp(static_cast<unsigned>(to_ull(argv[3])), static_cast<unsigned>(to_ull(argv[4])));
  msg->Pack();
  std::printf("%s\n", hex(msg->GetPackPointer(), msg->GetPackSize()).c_str());
  return 0;
}

int cmd_send_transform(int argc, char** argv) {
  if (argc < 20) usage("send-transform HOST PORT DEVICE VERSION COUNT SEC FRAC V0..V11 [KEY=VALUE ...]");
  const char* host = argv[2];
  const int port = static_cast<int>(to_ull(argv[3]));
  const char* device = argv[4];
  const unsigned long long version = to_ull(argv[5]);
  const unsigned long long count = to_ull(argv[6]);
  const unsigned sec = static_cast<unsigned>(to_ull(argv[7]));
  const unsigned frac = static_cast<unsigned>(to_ull(argv[8]));
  if (version != 1 && version != 2) usage("VERSION must be 1 or 2");
  std::map<std::string, std::string> meta;
  for (int i = 21; i < argc; ++i) {
    const char* eq = std::strchr(argv[i], '=');
    if (eq == nullptr) usage(std::string("metadata must be KEY=VALUE: ") + argv[i]);
    meta[std::string(argv[i], static_cast<size_t>(eq - argv[i]))] = std::string(eq + 1);
  }
  if (version == 1 && !meta.empty()) usage("metadata needs VERSION 2");

  igtl::ClientSocket::Pointer sock = igtl::ClientSocket::New();
  if (sock->ConnectToServer(host, port) != 0) {
    fail(std::string("cannot connect to ") + host + ":" + argv[3]);
  }
  for (unsigned long long i = 0; i < count; ++i) {
    igtl::TransformMessage::Pointer t = igtl::TransformMessage::New();
    t->SetDeviceName(device);
    t->SetTimeStamp(sec, static_cast<unsigned>(frac + i));
    set_matrix(t, argv + 9);
    t->Pack();
    int ok;
    if (version == 1) {
      ok = sock->Send(t->GetPackPointer(), t->GetPackSize());
    } else {
      std::vector<unsigned char> wire = to_v2(t, meta, static_cast<unsigned long>(i));
      ok = sock->Send(wire.data(), static_cast<int>(wire.size()));
    }
    if (!ok) fail("send failed");
  }
  sock->CloseSocket();
  return 0;
}

bool recv_exact(int fd, void* buf, size_t n, int timeout_ms) {
  unsigned char* p = static_cast<unsigned char*>(buf);
  size_t got = 0;
  while (got < n) {
    pollfd pfd{fd, POLLIN, 0};
    int r = poll(&pfd, 1, timeout_ms);
    if (r == 0) fail("timed out waiting for data");
    if (r < 0) fail(std::string("poll: ") + std::strerror(errno));
    ssize_t k = recv(fd, p + got, n - got, 0);
    if (k == 0) return false;
    if (k < 0) fail(std::string("recv: ") + std::strerror(errno));
    got += static_cast<size_t>(k);
  }
  return true;
}

// A library message of `type` for unpacking (nullptr for a type the peer does not decode).
igtl::MessageBase::Pointer make_message(const std::string& type) {
  igtl::MessageBase::Pointer m;
  if (type == "TRANSFORM") {
    igtl::TransformMessage::Pointer t = igtl::TransformMessage::New();
    m = t.GetPointer();
  } else if (type == "STATUS") {
    igtl::StatusMessage::Pointer s = igtl::StatusMessage::New();
    m = s.GetPointer();
  } else if (type == "STRING") {
    igtl::StringMessage::Pointer s = igtl::StringMessage::New();
    m = s.GetPointer();
  } else {
    m = igtl::MessageBase::New();
  }
  return m;
}

// Unpacks the v1 message `header` + `body` with the library, CRC checked (Unpack(1)).
igtl::MessageBase::Pointer unpack(const unsigned char* header, const unsigned char* body, int body_size,
                                  bool* crc_ok) {
  igtl::MessageHeader::Pointer h = igtl::MessageHeader::New();
  h->InitPack();
  std::memcpy(h->GetPackPointer(), header, kHeaderSize);
  if (!(h->Unpack() & igtl::MessageBase::UNPACK_HEADER)) fail("the library did not unpack the header");
  igtl::MessageBase::Pointer m = make_message(h->GetDeviceType());
  m->SetMessageHeader(h);
  m->AllocatePack();
  if (m->GetPackBodySize() != body_size) fail("library body size differs from the header's");
  if (body_size > 0) std::memcpy(m->GetPackBodyPointer(), body, body_size);
  int r = m->Unpack(1);
  *crc_ok = body_size == 0 || (r & igtl::MessageBase::UNPACK_BODY) != 0;
  return m;
}

void print_message(const unsigned char* header, const std::vector<unsigned char>& body) {
  igtl_header h;
  std::memcpy(&h, header, kHeaderSize);
  igtl_header_convert_byte_order(&h);
  const int version = h.version;

  // The CRC over the whole body, by the library (for v2 as for v1).
  // Library 1.11 unpacks header version 1 only (MessageBase::Unpack leaves a version 2 header
  // alone): a v1 message is unpacked and CRC-checked by the library's Unpack(1); for v2 the
  // library's crc64() checks the body, and the content goes to the library below as a v1
  // message without the extended header and metadata.
  bool crc_ok = false;
  igtl::MessageBase::Pointer m;
  if (version == 1) {
    m = unpack(header, body.data(), static_cast<int>(body.size()), &crc_ok);
  } else {
    crc_ok = crc64(const_cast<unsigned char*>(body.data()), body.size(), 0ULL) == h.crc;
  }

  std::string out = "{\"version\": " + std::to_string(version);
  out += ", \"type\": " + json_string(std::string(h.name, strnlen(h.name, 12)));
  out += ", \"device\": " + json_string(std::string(h.device_name, strnlen(h.device_name, 20)));
  out += ", \"sec\": " + std::to_string(h.timestamp >> 32);
  out += ", \"frac\": " + std::to_string(h.timestamp & 0xFFFFFFFFULL);
  out += ", \"body_size\": " + std::to_string(h.body_size);
  out += std::string(", \"crc_ok\": ") + (crc_ok ? "true" : "false");

  if (version == 2) {
    if (body.size() < static_cast<size_t>(kExtHeaderSize)) fail("v2 body shorter than the extended header");
    const unsigned ext = get_be16(&body[0]);
    const unsigned mh_size = get_be16(&body[2]);
    const unsigned long md_size = get_be32(&body[4]);
    const unsigned long message_id = get_be32(&body[8]);
    if (ext != static_cast<unsigned>(kExtHeaderSize) || ext + mh_size + md_size > body.size()) {
      fail("inconsistent v2 extended header");
    }
    const size_t content_size = body.size() - ext - mh_size - md_size;
    const unsigned char* mh = &body[body.size() - mh_size - md_size];
    const unsigned char* md = &body[body.size() - md_size];
    out += ", \"message_id\": " + std::to_string(message_id);
    out += ", \"metadata\": {";
    if (mh_size >= 2) {
      const unsigned count = get_be16(mh);
      if (2 + 8 * count != mh_size) fail("metadata header size differs from 2 + 8 * count");
      size_t off = 0;
      for (unsigned i = 0; i < count; ++i) {
        const unsigned ks = get_be16(mh + 2 + 8 * i);
        const unsigned long vs = get_be32(mh + 2 + 8 * i + 4);
        if (off + ks + vs > md_size) fail("metadata entries overrun the metadata");
        std::string key(reinterpret_cast<const char*>(md + off), ks);
        std::string value(reinterpret_cast<const char*>(md + off + ks), vs);
        off += ks + vs;
        out += (i ? ", " : "") + json_string(key) + ": " + json_string(value);
      }
      if (off != md_size) fail("metadata size differs from the entries' sizes");
    }
    out += "}";
    // The content alone, as a v1 message for the library.
    igtl_header h1 = h;
    h1.version = 1;
    h1.body_size = content_size;
    h1.crc = crc64(const_cast<unsigned char*>(&body[ext]), content_size, 0ULL);
    igtl_header_convert_byte_order(&h1);
    bool content_crc_ok = false;
    m = unpack(reinterpret_cast<const unsigned char*>(&h1), &body[ext], static_cast<int>(content_size),
               &content_crc_ok);
  }

  const std::string type = m->GetDeviceType();
  if (type == "TRANSFORM") {
    igtl::TransformMessage* t = dynamic_cast<igtl::TransformMessage*>(m.GetPointer());
    igtl::Matrix4x4 mat;
    t->GetMatrix(mat);
    out += ", \"matrix\": [";
    for (int i = 0; i < 4; ++i) {
      out += i ? ", [" : "[";
      for (int j = 0; j < 4; ++j) out += (j ? ", " : "") + json_float(mat[i][j]);
      out += "]";
    }
    out += "]";
  } else if (type == "STATUS") {
    igtl::StatusMessage* s = dynamic_cast<igtl::StatusMessage*>(m.GetPointer());
    out += ", \"status\": {\"code\": " + std::to_string(s->GetCode());
    out += ", \"subcode\": " + std::to_string(static_cast<long long>(s->GetSubCode()));
    out += ", \"error_name\": " + json_string(std::string(s->GetErrorName(), strnlen(s->GetErrorName(), 20)));
    out += ", \"message\": " + json_string(s->GetStatusString()) + "}";
  } else if (type == "STRING") {
    igtl::StringMessage* s = dynamic_cast<igtl::StringMessage*>(m.GetPointer());
    out += ", \"string\": {\"encoding\": " + std::to_string(s->GetEncoding());
    out += ", \"text\": " + json_string(s->GetString()) + "}";
  }
  out += "}";
  std::printf("%s\n", out.c_str());
  std::fflush(stdout);
}

// Reads n messages with `recv_exact` (false: the peer closed) and prints each (print_message).
void read_and_print(unsigned long long n, const std::function<bool(void*, size_t)>& recv_exact_fn) {
  for (unsigned long long i = 0; i < n; ++i) {
    unsigned char header[kHeaderSize];
    if (!recv_exact_fn(header, kHeaderSize)) fail("peer closed before all messages came");
    igtl_header h;
    std::memcpy(&h, header, kHeaderSize);
    igtl_header_convert_byte_order(&h);
    if (h.body_size > (1u << 20)) fail("body size over 1 MiB");
    std::vector<unsigned char> body(h.body_size);
    if (h.body_size > 0 && !recv_exact_fn(body.data(), body.size())) {
      fail("peer closed in the middle of a message");
    }
    print_message(header, body);
  }
}

void send_all(int fd, const void* data, size_t n) {
  const unsigned char* p = static_cast<const unsigned char*>(data);
  size_t sent = 0;
  while (sent < n) {
    ssize_t k = send(fd, p + sent, n - sent, MSG_NOSIGNAL);
    if (k < 0 && errno == EINTR) continue;
    if (k <= 0) fail(std::string("send: ") + std::strerror(errno));
    sent += static_cast<size_t>(k);
  }
}

int cmd_receive(int argc, char** argv) {
  if (argc != 6 && argc != 19) usage("receive HOST PORT N TIMEOUT_MS [DEVICE V0..V11]");
  const char* host = argv[2];
  const int port = static_cast<int>(to_ull(argv[3]));
  const unsigned long long n = to_ull(argv[4]);
  const int timeout_ms = static_cast<int>(to_ull(argv[5]));
  igtl::TransformMessage::Pointer greeting;
  if (argc == 19) {  // packed before listening: a usage error must not leave a client waiting
    greeting = igtl::TransformMessage::New();
    greeting->SetDeviceName(argv[6]);
    greeting->SetTimeStamp(static_cast<unsigned>(std::time(nullptr)), 0);
    set_matrix(greeting, argv + 7);
    greeting->Pack();
  }

  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  if (inet_pton(AF_INET, host, &addr.sin_addr) != 1) usage(std::string("HOST must be an IPv4 address: ") + host);
  int lfd = socket(AF_INET, SOCK_STREAM, 0);
  if (lfd < 0) fail(std::string("socket: ") + std::strerror(errno));
  if (bind(lfd, reinterpret_cast<sockaddr*>(&addr), sizeof addr) != 0) fail(std::string("bind: ") + std::strerror(errno));
  if (listen(lfd, 1) != 0) fail(std::string("listen: ") + std::strerror(errno));
  socklen_t len = sizeof addr;
  getsockname(lfd, reinterpret_cast<sockaddr*>(&addr), &len);
  std::printf("{\"listening\": %d}\n", ntohs(addr.sin_port));
  std::fflush(stdout);

  pollfd pfd{lfd, POLLIN, 0};
  if (poll(&pfd, 1, timeout_ms) <= 0) fail("no client connected in time");
  int fd = accept(lfd, nullptr, nullptr);
  if (fd < 0) fail(std::string("accept: ") + std::strerror(errno));
  close(lfd);
  if (greeting) send_all(fd, greeting->GetPackPointer(), static_cast<size_t>(greeting->GetPackSize()));

  read_and_print(n, [fd, timeout_ms](void* buf, size_t size) { return recv_exact(fd, buf, size, timeout_ms); });
  close(fd);
  return 0;
}

int cmd_read(int argc, char** argv) {
  if (argc < 6 || argc > 8) usage("read HOST PORT N TIMEOUT_MS [QUERY_VERSION [QUERY_DEVICE]]");
  const char* host = argv[2];
  const int port = static_cast<int>(to_ull(argv[3]));
  const unsigned long long n = to_ull(argv[4]);
  const int timeout_ms = static_cast<int>(to_ull(argv[5]));
  const unsigned long long query_version = argc >= 7 ? to_ull(argv[6]) : 0;
  const char* query_device = argc == 8 ? argv[7] : "";
  if (argc >= 7 && query_version != 1 && query_version != 2) usage("QUERY_VERSION must be 1 or 2");
  if (timeout_ms <= 0) usage("TIMEOUT_MS must be positive");

  igtl::ClientSocket::Pointer sock = igtl::ClientSocket::New();
  if (sock->ConnectToServer(host, port) != 0) fail(std::string("cannot connect to ") + host + ":" + argv[3]);
  sock->SetReceiveTimeout(timeout_ms);
  if (query_version != 0) {
    igtl::GetStatusMessage::Pointer q = igtl::GetStatusMessage::New();
    q->SetDeviceName(query_device);
    q->SetTimeStamp(static_cast<unsigned>(std::time(nullptr)), 0);
    q->Pack();
    int ok;
    if (query_version == 1) {
      ok = sock->Send(q->GetPackPointer(), q->GetPackSize());
    } else {
      std::vector<unsigned char> wire = to_v2(q, std::map<std::string, std::string>(), 0);
      ok = sock->Send(wire.data(), static_cast<int>(wire.size()));
    }
    if (!ok) fail("send failed");
  }
  igtl::ClientSocket* s = sock.GetPointer();
  read_and_print(n, [s](void* buf, size_t size) {
    char* p = static_cast<char*>(buf);
    size_t got = 0;
    while (got < size) {  // the library's Receive reads less than asked when a timeout is set
      int k = s->Receive(p + got, static_cast<int>(size - got));
      if (k < 0) fail("timed out waiting for data");
      if (k == 0) return false;
      got += static_cast<size_t>(k);
    }
    return true;
  });
  sock->CloseSocket();
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2) usage("no mode given");
  const std::string mode = argv[1];
  if (mode == "pack-transform" || mode == "pack-status" || mode == "pack-string" || mode == "pack-query") {
    return cmd_pack(argc, argv);
  }
  if (mode == "send-transform") return cmd_send_transform(argc, argv);
  if (mode == "receive") return cmd_receive(argc, argv);
  if (mode == "read") return cmd_read(argc, argv);
  usage("unknown mode " + mode);
}
