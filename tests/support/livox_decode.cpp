// Livox's own packet layouts as the reference for soar_client.livox (tests/client/test_livox_sdk_structs.py):
// the official packed structs of Livox-SDK (SDK1, sdk_core/include/livox_def.h: LivoxEthPacket,
// LivoxRawPoint, LivoxExtendRawPoint, LivoxDualExtendRawPoint, LivoxTripleExtendRawPoint, LivoxImuPoint) and
// Livox-SDK2 (include/livox_lidar_def.h: LivoxLidarEthernetPacket, LivoxLidarCartesianHigh/LowRawPoint,
// LivoxLidarDoubleEchoRawPoint, LivoxLidarImuRawPoint), both headers included unchanged (they need only
// <stdint.h>; no shim), laid over each UDP payload of a classic pcap (Ethernet/IPv4/UDP: payload at frame+42).
// Metres as the ROS drivers convert: SDK1 x / 1000.0f (livox_ros_driver lds.h RawPointConvert), SDK2
// x / 1000.0 or x / 100.0 as float (livox_ros_driver2 pub_handler.cpp ProcessCartesianHigh/LowPoint). SDK1
// PPS+GPS (timestamp_type 3) stamps as livox_ros_driver lds.cpp RawLdsStampToNs: timegm(UTC year, month, day,
// hour) s * 1e6 + the u32 us at timestamp[4..7], * 1000; other stamps: the u64 ns. SDK1 packet sizes as
// livox_ros_driver lds.h data_type_info_pair_table (points per packet 100, 96, 48, 1, 30); SDK2: the header's
// length and dot_num; point interval time_interval * 100 / dot_num ns (pub_handler.cpp).
// usage: livox_decode in.pcap out.bin   (build: g++ -std=c++14 -I<livox_def.h dir> -I<livox_lidar_def.h dir>)
// out.bin: per echo (zero points included) / IMU packet, packed little-endian:
//   u32 pcap record index, u8 sdk (1|2), u8 data_type, u8 echo, u8 timestamp_type, u32 record index in packet,
//   u32 point interval ns (SDK2; SDK1 0: its interval is the model's, not in the packet), u64 timestamp ns,
//   i32 raw x, y, z (the struct's fields: mm, or cm for SDK2 data type 2; IMU 0), f32 x, y, z (m; IMU acc g)
#include "livox_def.h"
#include "livox_lidar_def.h"

#include <cstdio>
#include <cstring>
#include <ctime>
#include <fstream>
#include <iterator>
#include <vector>

#pragma pack(push, 1)
struct Rec {
  uint32_t pkt;
  uint8_t sdk, data_type, echo, timestamp_type;
  uint32_t index, interval_ns;
  uint64_t ts_ns;
  int32_t raw[3];
  float xyz[3];
};
#pragma pack(pop)
static_assert(sizeof(Rec) == 48, "record layout");

static FILE* out;
static Rec head;

static void point(uint32_t index, uint8_t echo, int32_t x, int32_t y, int32_t z, double unit_div, bool sdk1) {
  Rec r = head;
  r.index = index;
  r.echo = echo;
  r.raw[0] = x, r.raw[1] = y, r.raw[2] = z;
  if (sdk1) {  // livox_ros_driver lds.h: dst_point->x = raw_point->x / 1000.0f
    r.xyz[0] = x / 1000.0f, r.xyz[1] = y / 1000.0f, r.xyz[2] = z / 1000.0f;
  } else {  // livox_ros_driver2 pub_handler.cpp: point.x = raw[i].x / 1000.0 (/ 100.0 low), float
    r.xyz[0] = (float)(x / unit_div), r.xyz[1] = (float)(y / unit_div), r.xyz[2] = (float)(z / unit_div);
  }
  fwrite(&r, sizeof r, 1, out);
}

static void imu(float ax, float ay, float az) {
  Rec r = head;
  r.xyz[0] = ax, r.xyz[1] = ay, r.xyz[2] = az;
  fwrite(&r, sizeof r, 1, out);
}

static uint64_t sdk1_stamp(const LivoxEthPacket* p) {
  uint64_t ns;
  memcpy(&ns, p->timestamp, 8);
  if (p->timestamp_type != kTimestampTypePpsGps) return ns;
  struct tm utc = {};
  utc.tm_year = p->timestamp[0] + 100, utc.tm_mon = p->timestamp[1] - 1, utc.tm_mday = p->timestamp[2];
  utc.tm_hour = p->timestamp[3];
  uint32_t us;
  memcpy(&us, p->timestamp + 4, 4);
  return ((uint64_t)timegm(&utc) * 1000000 + us) * 1000;
}

// SDK1: a point packet's records, or 0 for another payload; n: points per packet (lds.h's table)
static int sdk1(const uint8_t* b, size_t size) {
  const LivoxEthPacket* p = reinterpret_cast<const LivoxEthPacket*>(b);
  const size_t h = sizeof(LivoxEthPacket) - 1;  // 18: up to data[]
  size_t rec = 0, n = 0;
  switch (p->data_type) {
    case kCartesian: rec = sizeof(LivoxRawPoint), n = 100; break;
    case kExtendCartesian: rec = sizeof(LivoxExtendRawPoint), n = 96; break;
    case kDualExtendCartesian: rec = sizeof(LivoxDualExtendRawPoint), n = 48; break;
    case kTripleExtendCartesian: rec = sizeof(LivoxTripleExtendRawPoint), n = 30; break;
    case kImu: rec = sizeof(LivoxImuPoint), n = 1; break;
    default: return 0;
  }
  if (size != h + rec * n) return 0;
  head.sdk = 1, head.data_type = p->data_type, head.timestamp_type = p->timestamp_type;
  head.ts_ns = sdk1_stamp(p), head.interval_ns = 0;
  const uint8_t* d = p->data;
  for (uint32_t i = 0; i < n; i++) {
    switch (p->data_type) {
      case kCartesian: {
        const LivoxRawPoint* q = reinterpret_cast<const LivoxRawPoint*>(d) + i;
        point(i, 0, q->x, q->y, q->z, 1000, true);
      } break;
      case kExtendCartesian: {
        const LivoxExtendRawPoint* q = reinterpret_cast<const LivoxExtendRawPoint*>(d) + i;
        point(i, 0, q->x, q->y, q->z, 1000, true);
      } break;
      case kDualExtendCartesian: {
        const LivoxDualExtendRawPoint* q = reinterpret_cast<const LivoxDualExtendRawPoint*>(d) + i;
        point(i, 0, q->x1, q->y1, q->z1, 1000, true);
        point(i, 1, q->x2, q->y2, q->z2, 1000, true);
      } break;
      case kTripleExtendCartesian: {
        const LivoxTripleExtendRawPoint* q = reinterpret_cast<const LivoxTripleExtendRawPoint*>(d) + i;
        point(i, 0, q->x1, q->y1, q->z1, 1000, true);
        point(i, 1, q->x2, q->y2, q->z2, 1000, true);
        point(i, 2, q->x3, q->y3, q->z3, 1000, true);
      } break;
      case kImu: {
        const LivoxImuPoint* q = reinterpret_cast<const LivoxImuPoint*>(d);
        imu(q->acc_x, q->acc_y, q->acc_z);
      } break;
    }
  }
  return 1;
}

static int sdk2(const uint8_t* b, size_t size) {
  const LivoxLidarEthernetPacket* p = reinterpret_cast<const LivoxLidarEthernetPacket*>(b);
  const size_t h = sizeof(LivoxLidarEthernetPacket) - 1;  // 36: up to data[]
  if (size < h || p->length != size) return 0;
  size_t rec = 0;
  switch (p->data_type) {
    case kLivoxLidarCartesianCoordinateHighData: rec = sizeof(LivoxLidarCartesianHighRawPoint); break;
    case kLivoxLidarCartesianCoordinateLowData: rec = sizeof(LivoxLidarCartesianLowRawPoint); break;
    case kLivoxLidarDoubleEchoData: rec = sizeof(LivoxLidarDoubleEchoRawPoint); break;
    case kLivoxLidarImuData: rec = sizeof(LivoxLidarImuRawPoint); break;
    default: return 0;
  }
  if (size != h + rec * p->dot_num) return 0;
  head.sdk = 2, head.data_type = p->data_type, head.timestamp_type = p->time_type;
  memcpy(&head.ts_ns, p->timestamp, 8);
  head.interval_ns = p->dot_num ? p->time_interval * 100 / p->dot_num : 0;  // pub_handler.cpp
  const uint8_t* d = p->data;
  for (uint32_t i = 0; i < p->dot_num; i++) {
    switch (p->data_type) {
      case kLivoxLidarCartesianCoordinateHighData: {
        const LivoxLidarCartesianHighRawPoint* q = reinterpret_cast<const LivoxLidarCartesianHighRawPoint*>(d) + i;
        point(i, 0, q->x, q->y, q->z, 1000.0, false);
      } break;
      case kLivoxLidarCartesianCoordinateLowData: {
        const LivoxLidarCartesianLowRawPoint* q = reinterpret_cast<const LivoxLidarCartesianLowRawPoint*>(d) + i;
        point(i, 0, q->x, q->y, q->z, 100.0, false);
      } break;
      case kLivoxLidarDoubleEchoData: {  // not in livox_ros_driver2; x1.. then x2.., mm as CartesianHigh
        const LivoxLidarDoubleEchoRawPoint* q = reinterpret_cast<const LivoxLidarDoubleEchoRawPoint*>(d) + i;
        point(i, 0, q->x1, q->y1, q->z1, 1000.0, false);
        point(i, 1, q->x2, q->y2, q->z2, 1000.0, false);
      } break;
      case kLivoxLidarImuData: {
        const LivoxLidarImuRawPoint* q = reinterpret_cast<const LivoxLidarImuRawPoint*>(d) + i;
        imu(q->acc_x, q->acc_y, q->acc_z);
      } break;
    }
  }
  return 1;
}

int main(int argc, char** argv) {
  if (argc < 3) {
    fprintf(stderr, "usage: livox_decode in.pcap out.bin\n");
    return 2;
  }
  std::ifstream f(argv[1], std::ios::binary);
  std::vector<uint8_t> buf((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  uint32_t magic;
  if (buf.size() < 24 || (memcpy(&magic, buf.data(), 4), magic != 0xA1B2C3D4)) {
    fprintf(stderr, "not a little-endian microsecond classic pcap\n");
    return 1;
  }
  out = fopen(argv[2], "wb");
  size_t at = 24;
  uint32_t k = 0, n1 = 0, n2 = 0, other = 0;
  while (at + 16 <= buf.size()) {
    uint32_t incl;
    memcpy(&incl, &buf[at + 8], 4);
    if (at + 16 + incl > buf.size()) break;
    const uint8_t* p = &buf[at + 16 + 42];
    size_t n = incl >= 42 ? incl - 42 : 0;
    head = Rec();
    head.pkt = k;
    if (n > 0 && p[0] == 5 && sdk1(p, n)) n1++;
    else if (n > 0 && p[0] == 0 && sdk2(p, n)) n2++;
    else other++;
    at += 16 + incl, k++;
  }
  fclose(out);
  fprintf(stderr, "packets %u: SDK1 %u, SDK2 %u, other %u\n", k, n1, n2, other);
  return 0;
}
