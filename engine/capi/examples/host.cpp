// A C++ host of libautograsp, built with pkg-config only:
//
//   c++ -std=c++17 host.cpp $(pkg-config --cflags --libs autograsp) -o host_cpp
//   ./host_cpp CHECKPOINT [STEPS]
//
// A small RAII wrapper over the C ABI (copy it into a host): each handle
// is owned by one object that frees it, and every status other than AG_OK
// is thrown as autograsp::Error, which carries the status and the
// library's message. main runs STEPS (default 5) steps of the control loop
// on a synthetic frame, and shows that a missing checkpoint is an
// exception with AG_ERR_CHECKPOINT. engine/capi/check-install.sh builds
// and runs it against an installed prefix.
#include <autograsp.h>

#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <iostream>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace autograsp {

// A failed call: its status and the library's one-line message.
class Error : public std::runtime_error {
 public:
  Error(ag_status status, const std::string &call)
      : std::runtime_error(call + ": " + ag_last_error()), status_(status) {}
  ag_status status() const { return status_; }

 private:
  ag_status status_;
};

inline void check(ag_status status, const char *call) {
  if (status != AG_OK) throw Error(status, call);
}

// Owns one handle of type T, freed by Free; move-only.
template <typename T, ag_status (*Free)(T *)>
class Handle {
 public:
  Handle() = default;
  ~Handle() { reset(); }
  Handle(Handle &&other) noexcept : h_(std::exchange(other.h_, nullptr)) {}
  Handle &operator=(Handle &&other) noexcept {
    if (this != &other) {
      reset();
      h_ = std::exchange(other.h_, nullptr);
    }
    return *this;
  }
  Handle(const Handle &) = delete;
  Handle &operator=(const Handle &) = delete;
  T *get() const { return h_; }
  T **out() { return &h_; }

 private:
  void reset() {
    if (h_) Free(h_);
    h_ = nullptr;
  }
  T *h_ = nullptr;
};

class Options {
 public:
  Options() { check(ag_options_new(h_.out()), "ag_options_new"); }
  Options &device(ag_device d) {
    check(ag_options_set_device(h_.get(), d), "ag_options_set_device");
    return *this;
  }
  Options &cpu_threads(uint32_t n) {
    check(ag_options_set_cpu_threads(h_.get(), n), "ag_options_set_cpu_threads");
    return *this;
  }
  Options &cpu_yield(bool yield) {
    check(ag_options_set_cpu_yield(h_.get(), yield), "ag_options_set_cpu_yield");
    return *this;
  }
  Options &cpu_nice(int32_t nice) {
    check(ag_options_set_cpu_nice(h_.get(), nice), "ag_options_set_cpu_nice");
    return *this;
  }
  const ag_options *get() const { return h_.get(); }

 private:
  Handle<ag_options, ag_options_free> h_;
};

class Policy {
 public:
  Policy(const std::string &checkpoint, const Options &options) {
    check(ag_policy_load(AG_ABI_VERSION, checkpoint.c_str(), options.get(), h_.out()),
          "ag_policy_load");
    check(ag_policy_config(h_.get(), &config_), "ag_policy_config");
  }
  const ag_config &config() const { return config_; }
  std::string device() const {
    std::string s(ag_policy_device(h_.get(), nullptr, 0), '\0');
    ag_policy_device(h_.get(), &s[0], s.size() + 1);
    return s;
  }
  // One step: chunk x joints joint targets in degrees.
  std::vector<float> infer(const std::vector<uint8_t> &frame, const std::vector<float> &proprio,
                           const std::vector<float> &latent) {
    std::vector<float> actions(static_cast<size_t>(config_.chunk) * config_.joints);
    check(ag_policy_infer(h_.get(), frame.data(), frame.size(), proprio.data(), proprio.size(),
                          latent.data(), latent.size(), actions.data(), actions.size()),
          "ag_policy_infer");
    return actions;
  }

 private:
  Handle<ag_policy, ag_policy_close> h_;
  ag_config config_{};
};

class Ensemble {
 public:
  Ensemble(float m, uint32_t chunk, uint32_t joints) : joints_(joints) {
    check(ag_ensemble_new(m, chunk, joints, h_.out()), "ag_ensemble_new");
  }
  void push(uint64_t step, const std::vector<float> &chunk) {
    check(ag_ensemble_push(h_.get(), step, chunk.data(), chunk.size()), "ag_ensemble_push");
  }
  std::vector<float> command(uint64_t step) {
    std::vector<float> out(joints_);
    check(ag_ensemble_command(h_.get(), step, out.data(), out.size()), "ag_ensemble_command");
    return out;
  }

 private:
  Handle<ag_ensemble, ag_ensemble_free> h_;
  uint32_t joints_;
};

}  // namespace autograsp

int main(int argc, char **argv) {
  if (argc < 2 || argc > 3) {
    std::cerr << "usage: " << argv[0] << " CHECKPOINT [STEPS]\n";
    return 2;
  }
  int steps = argc == 3 ? std::atoi(argv[2]) : 5;
  try {
    autograsp::Options options;
    options.device(AG_DEVICE_CPU).cpu_threads(2).cpu_yield(true);
    // A refusal is an exception with its status.
    try {
      options.cpu_nice(99);
      std::cerr << "cpu_nice 99 was accepted\n";
      return 1;
    } catch (const autograsp::Error &e) {
      if (e.status() != AG_ERR_ARGUMENT) throw;
    }
    try {
      autograsp::Policy missing("/nonexistent/checkpoint.safetensors", options);
      std::cerr << "a missing checkpoint loaded\n";
      return 1;
    } catch (const autograsp::Error &e) {
      if (e.status() != AG_ERR_CHECKPOINT) throw;
      std::cout << "missing checkpoint: " << e.what() << "\n";
    }

    autograsp::Policy policy(argv[1], options);
    const ag_config &c = policy.config();
    std::cout << "model " << c.image_width << "x" << c.image_height << " on " << policy.device()
              << "\n";
    std::vector<uint8_t> frame(static_cast<size_t>(c.image_height) * c.image_width * 3);
    std::vector<float> proprio(static_cast<size_t>(c.history) * (c.joints + c.forces));
    std::vector<float> latent(c.latent_dim);
    autograsp::Ensemble ensemble(0.01f, c.chunk, c.joints);
    std::vector<float> command;
    for (int step = 0; step < steps; step++) {
      for (size_t i = 0; i < frame.size(); i++) frame[i] = static_cast<uint8_t>(i * 5 + step);
      ensemble.push(static_cast<uint64_t>(step), policy.infer(frame, proprio, latent));
      command = ensemble.command(static_cast<uint64_t>(step));
      for (float v : command)
        if (!std::isfinite(v)) throw std::runtime_error("a command is not finite");
    }
    std::cout << steps << " steps; last command, joint 0: " << command.at(0) << " degrees\n";
  } catch (const std::exception &e) {
    std::cerr << "error: " << e.what() << "\n";
    return 1;
  }
  return 0;
}
