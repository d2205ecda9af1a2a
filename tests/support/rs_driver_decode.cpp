// RoboSense's own decoder (rs_driver, BSD-3, its headers unchanged) on a classic pcap's UDP payloads
// (Ethernet/IPv4/UDP), as the reference for soar_client.robosense (tests/client/test_robosense_rs_driver.py).
// usage: rs_driver_decode <RS16|RS32|RSBP|RSHELIOS|RSHELIOS_16P> in.pcap out.bin
// out.bin: per point record: u32 frame, f32 x, f32 y, f32 z, f64 ts, u16 ring  (dense_points=false)
#include <array>  // rs_driver decoder_RSEMX.hpp uses std::array without including it
#include <rs_driver/msg/point_cloud_msg.hpp>
#include <rs_driver/driver/decoder/decoder_factory.hpp>
#include <cstdio>
#include <fstream>
#include <vector>
#include <string>
using namespace robosense::lidar;
typedef PointCloudT<PointXYZIRT> Cloud;

int main(int argc, char** argv) {
  if (argc < 4) { fprintf(stderr, "usage\n"); return 2; }
  std::string t = argv[1];
  LidarType type = t == "RS16" ? LidarType::RS16 : t == "RS32" ? LidarType::RS32 : t == "RSBP" ? LidarType::RSBP
                 : t == "RSHELIOS" ? LidarType::RSHELIOS : t == "RSHELIOS_16P" ? LidarType::RSHELIOS_16P : LidarType::RS_MEMS;
  RSDecoderParam param;
  param.use_lidar_clock = true;
  param.dense_points = (argc > 4 && std::string(argv[4]) == "dense");
  param.wait_for_difop = true;
  auto dec = DecoderFactory<Cloud>::createDecoder(type, param);
  std::vector<std::shared_ptr<Cloud>> frames;
  dec->point_cloud_ = std::make_shared<Cloud>();
  int nerr = 0;
  dec->regCallback([&](const Error& e) { if (nerr++ < 5) fprintf(stderr, "rs_driver error: %s\n", e.toString().c_str()); },
                   [&](uint16_t height, double ts) {   // as LidarDriverImpl::splitFrame
                     if (dec->point_cloud_->points.size() > 0) {
                       dec->point_cloud_->timestamp = ts;
                       frames.push_back(dec->point_cloud_);
                       dec->point_cloud_ = std::make_shared<Cloud>();
                     }
                   });
  std::ifstream f(argv[2], std::ios::binary);
  std::vector<char> buf((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  size_t at = 24; int nd = 0, nm = 0;
  static const uint8_t DIFOP[8] = {0xA5, 0xFF, 0x00, 0x5A, 0x11, 0x11, 0x55, 0x55};
  while (at + 16 <= buf.size()) {
    uint32_t incl; memcpy(&incl, &buf[at + 8], 4);
    const uint8_t* fr = (const uint8_t*)&buf[at + 16];
    const uint8_t* p = fr + 42; size_t n = incl - 42;
    if (memcmp(p, DIFOP, 8) == 0) { dec->processDifopPkt(p, n); nd++; }
    else { dec->processMsopPkt(p, n); nm++; }
    at += 16 + incl;
  }
  FILE* o = fopen(argv[3], "wb");
  for (size_t k = 0; k < frames.size(); k++)
    for (auto& q : frames[k]->points) {
      uint32_t fk = k; fwrite(&fk, 4, 1, o); fwrite(&q.x, 4, 1, o); fwrite(&q.y, 4, 1, o); fwrite(&q.z, 4, 1, o);
      fwrite(&q.timestamp, 8, 1, o); fwrite(&q.ring, 2, 1, o);
    }
  fclose(o);
  fprintf(stderr, "difop %d msop %d frames %zu (+%zu points unsplit)\n", nd, nm, frames.size(), dec->point_cloud_->points.size());
  return 0;
}
