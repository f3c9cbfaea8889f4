// An OpenIGTLink client built on the reference library (Debian's libopenigtlink-dev, the C++
// library 3D Slicer's OpenIGTLinkIF builds on). It connects to endo-edge, asks for the status
// and the whole map, then decodes every message until the server closes the connection or
// SECONDS pass: each body's CRC is checked by the library (Unpack(1)), TRANSFORM, POLYDATA,
// IMAGE and STATUS are decoded, and a JSON summary is printed on stdout.
//
//   igtl_client HOST PORT SECONDS
//
// Built and run by tests/tests/igtl.rs.

#include <igtlClientSocket.h>
#include <igtlImageMessage.h>
#include <igtlMessageHeader.h>
#include <igtlPolyDataMessage.h>
#include <igtlStatusMessage.h>
#include <igtlTransformMessage.h>

#include <algorithm>
#include <cmath>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <iostream>
#include <map>
#include <sstream>
#include <string>
#include <vector>

namespace {

struct Model {
  int points = 0;
  int polygons = 0;
  int triangles = 0;
  int colour_components = 0;
  bool colours_in_range = true;
  int versions = 0;
};

double now_unix_s() {
  using namespace std::chrono;
  return duration_cast<duration<double>>(system_clock::now().time_since_epoch()).count();
}

double percentile(std::vector<double> v, double q) {
  if (v.empty()) return -1.0;
  std::sort(v.begin(), v.end());
  size_t i = static_cast<size_t>(q * (v.size() - 1) + 0.5);
  return v[std::min(i, v.size() - 1)];
}

std::string json_string(const std::string& s) {
  std::string out = "\"";
  for (char c : s) {
    if (c == '"' || c == '\\') out += '\\';
    if (static_cast<unsigned char>(c) >= 0x20) out += c;
  }
  return out + "\"";
}

bool send_request(igtl::ClientSocket::Pointer& socket, igtl::MessageBase* msg) {
  msg->Pack();
  return socket->Send(msg->GetPackPointer(), msg->GetPackSize()) != 0;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 4) {
    std::cerr << "usage: igtl_client HOST PORT SECONDS\n";
    return 2;
  }
  const char* host = argv[1];
  int port = std::atoi(argv[2]);
  double seconds = std::atof(argv[3]);
  igtl::ClientSocket::Pointer socket = igtl::ClientSocket::New();
  if (socket->ConnectToServer(host, port) != 0) {
    std::cerr << "igtl_client: cannot connect to " << host << ":" << port << "\n";
    return 1;
  }
  igtl::GetStatusMessage::Pointer get_status = igtl::GetStatusMessage::New();
  get_status->SetDeviceName("endo-edge");
  igtl::GetPolyDataMessage::Pointer get_poly = igtl::GetPolyDataMessage::New();
  get_poly->SetDeviceName("");
  if (!send_request(socket, get_status.GetPointer()) || !send_request(socket, get_poly.GetPointer())) {
    std::cerr << "igtl_client: cannot send the requests\n";
    return 1;
  }

  long transforms = 0, images = 0, statuses = 0, polydata = 0, other = 0, crc_errors = 0, bad = 0;
  int last_status_code = -1;
  std::string last_status_name, last_status_text;
  float last_t[3] = {0, 0, 0};
  float max_rotation_error = 0;
  int image_size[3] = {0, 0, 0};
  int image_components = 0, image_scalar = 0;
  float image_spacing[3] = {0, 0, 0};
  std::vector<double> transform_latency_ms, polydata_latency_ms;
  std::map<std::string, Model> models;
  const double end = now_unix_s() + seconds;

  igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
  while (now_unix_s() < end) {
    header->InitPack();
    int r = socket->Receive(header->GetPackPointer(), header->GetPackSize());
    if (r == 0) break;  // the server closed the connection
    if (r != header->GetPackSize()) {
      ++bad;
      break;
    }
    header->Unpack();
    const std::string type = header->GetDeviceType();
    const std::string device = header->GetDeviceName();
    igtl::MessageBase::Pointer body;
    igtl::TransformMessage::Pointer tm;
    igtl::PolyDataMessage::Pointer pm;
    igtl::ImageMessage::Pointer im;
    igtl::StatusMessage::Pointer sm;
    if (type == "TRANSFORM") {
      tm = igtl::TransformMessage::New();
      body = tm.GetPointer();
    } else if (type == "POLYDATA") {
      pm = igtl::PolyDataMessage::New();
      body = pm.GetPointer();
    } else if (type == "IMAGE") {
      im = igtl::ImageMessage::New();
      body = im.GetPointer();
    } else if (type == "STATUS") {
      sm = igtl::StatusMessage::New();
      body = sm.GetPointer();
    } else {
      ++other;
      socket->Skip(header->GetBodySizeToRead(), 0);
      continue;
    }
    body->SetMessageHeader(header);
    body->AllocatePack();
    if (socket->Receive(body->GetPackBodyPointer(), body->GetPackBodySize()) != body->GetPackBodySize()) {
      ++bad;
      break;
    }
    int c = body->Unpack(1);
    if (!(c & igtl::MessageHeader::UNPACK_BODY)) {
      ++crc_errors;
      continue;
    }
    if (tm) {
      ++transforms;
      igtl::Matrix4x4 m;
      tm->GetMatrix(m);
      for (int i = 0; i < 3; ++i) last_t[i] = m[i][3];
      // The rotation must be orthonormal: each column of unit length.
      for (int j = 0; j < 3; ++j) {
        float n = m[0][j] * m[0][j] + m[1][j] * m[1][j] + m[2][j] * m[2][j];
        max_rotation_error = std::max(max_rotation_error, std::abs(n - 1.0f));
      }
      unsigned int sec = 0, frac = 0;
      tm->GetTimeStamp(&sec, &frac);
      double sent = sec + frac / 4294967296.0;
      transform_latency_ms.push_back((now_unix_s() - sent) * 1000.0);
    } else if (pm) {
      ++polydata;
      unsigned int psec = 0, pfrac = 0;
      pm->GetTimeStamp(&psec, &pfrac);
      polydata_latency_ms.push_back((now_unix_s() - (psec + pfrac / 4294967296.0)) * 1000.0);
      Model& model = models[device];
      ++model.versions;
      model.points = pm->GetPoints() ? pm->GetPoints()->GetNumberOfPoints() : 0;
      model.polygons = pm->GetPolygons() ? pm->GetPolygons()->GetNumberOfCells() : 0;
      model.triangles = 0;
      for (int i = 0; i < model.polygons; ++i) {
        if (pm->GetPolygons()->GetCellSize(i) == 3) ++model.triangles;
      }
      model.colour_components = 0;
      for (int a = 0; a < pm->GetNumberOfAttributes(); ++a) {
        igtl::PolyDataAttribute* att = pm->GetAttribute(a);
        if (std::string(att->GetName()) != "RGB") continue;
        model.colour_components = att->GetNumberOfComponents();
        std::vector<igtlFloat32> v(att->GetNumberOfComponents() * att->GetSize());
        att->GetData(v.data());
        for (float x : v) model.colours_in_range &= (x >= 0.0f && x <= 1.0f);
      }
    } else if (im) {
      ++images;
      im->GetDimensions(image_size);
      image_components = im->GetNumComponents();
      image_scalar = im->GetScalarType();
      im->GetSpacing(image_spacing);
    } else if (sm) {
      ++statuses;
      last_status_code = sm->GetCode();
      last_status_name = sm->GetErrorName();
      last_status_text = sm->GetStatusString();
    }
  }
  socket->CloseSocket();

  long points = 0, polygons = 0, triangles = 0, nonempty = 0;
  bool colours_ok = true;
  std::ostringstream per_model;
  bool first = true;
  for (const auto& kv : models) {
    const Model& m = kv.second;
    if (m.points > 0) ++nonempty;
    points += m.points;
    polygons += m.polygons;
    triangles += m.triangles;
    colours_ok &= m.colours_in_range && (m.points == 0 || m.colour_components == 3);
    per_model << (first ? "" : ",") << json_string(kv.first) << ":[" << m.points << "," << m.polygons << "]";
    first = false;
  }
  std::cout << "{\"transforms\":" << transforms << ",\"polydata\":" << polydata << ",\"images\":" << images
            << ",\"statuses\":" << statuses << ",\"other\":" << other << ",\"crc_errors\":" << crc_errors
            << ",\"bad\":" << bad << ",\"models\":" << models.size() << ",\"nonempty_models\":" << nonempty
            << ",\"points\":" << points << ",\"polygons\":" << polygons << ",\"triangles\":" << triangles
            << ",\"colours_ok\":" << (colours_ok ? "true" : "false") << ",\"per_model\":{" << per_model.str() << "}"
            << ",\"last_translation\":[" << last_t[0] << "," << last_t[1] << "," << last_t[2] << "]"
            << ",\"max_rotation_error\":" << max_rotation_error
            << ",\"image_size\":[" << image_size[0] << "," << image_size[1] << "," << image_size[2] << "]"
            << ",\"image_components\":" << image_components << ",\"image_scalar\":" << image_scalar
            << ",\"image_spacing\":[" << image_spacing[0] << "," << image_spacing[1] << "," << image_spacing[2] << "]"
            << ",\"last_status_code\":" << last_status_code << ",\"last_status_name\":" << json_string(last_status_name)
            << ",\"last_status_text_len\":" << last_status_text.size()
            << ",\"transform_latency_ms_p50\":" << percentile(transform_latency_ms, 0.5)
            << ",\"transform_latency_ms_p99\":" << percentile(transform_latency_ms, 0.99)
            << ",\"polydata_latency_ms_p50\":" << percentile(polydata_latency_ms, 0.5)
            << ",\"polydata_latency_ms_p99\":" << percentile(polydata_latency_ms, 0.99) << "}" << std::endl;
  return 0;
}
