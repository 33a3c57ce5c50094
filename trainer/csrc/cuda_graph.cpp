// CUDA graphs: at::cuda::CUDAGraph, which tch does not bind. Work is captured once on a side
// stream (capture refuses the default stream), as torch.cuda.graph does, and replayed with
// one launch instead of one per kernel.
//
// Compiled only where libtorch has CUDA (see build.rs). Streams and events go through c10's
// device-generic interfaces, so nothing here calls the CUDA runtime itself: libtorch_cuda
// and libc10_cuda do, and this code needs their symbols only.

#include <ATen/cuda/CUDAGraph.h>
#include <c10/core/Event.h>
#include <c10/core/StreamGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <cstdio>
#include <exception>
#include <memory>
#include <optional>

namespace {

int report(const std::exception& e, char* err, size_t err_len) {
  if (err_len > 0) std::snprintf(err, err_len, "%s", e.what());
  return 1;
}

// Orders everything queued on `before` ahead of what is queued on `after` from now on.
void order(const c10::Stream& before, const c10::Stream& after) {
  c10::Event event(c10::DeviceType::CUDA);
  event.record(before);
  event.block(after);
}

struct Graph {
  explicit Graph(c10::DeviceIndex device)
      : outer(c10::cuda::getCurrentCUDAStream(device).unwrap()),
        side(c10::cuda::getStreamFromPool(false, device).unwrap()) {}

  at::cuda::CUDAGraph graph;
  c10::Stream outer;
  c10::Stream side;
  std::optional<c10::StreamGuard> capturing;
};

}  // namespace

extern "C" {

// Starts capturing the calling thread's work on `device` into a new graph; returns it, or
// null with the reason in `err`. Thread-local capture: other threads (the data loader
// pinning host memory) keep working meanwhile. With `share` (another graph) the new one
// allocates from that graph's memory pool instead of a pool of its own.
void* sgwam_cuda_graph_begin(int device, void* share, char* err, size_t err_len) {
  try {
    auto graph = std::make_unique<Graph>(static_cast<c10::DeviceIndex>(device));
    const c10::MempoolId_t pool =
        share == nullptr ? c10::MempoolId_t{0, 0} : static_cast<Graph*>(share)->graph.pool();
    order(graph->outer, graph->side);
    graph->capturing.emplace(graph->side);
    graph->graph.capture_begin(pool, cudaStreamCaptureModeThreadLocal);
    return graph.release();
  } catch (const std::exception& e) {
    report(e, err, err_len);
    return nullptr;
  }
}

// Ends the capture (also after a failure inside it, which this then reports) and puts the
// calling thread back on the stream it was on.
int sgwam_cuda_graph_end(void* handle, char* err, size_t err_len) {
  auto* graph = static_cast<Graph*>(handle);
  try {
    graph->graph.capture_end();
    graph->capturing.reset();
    order(graph->side, graph->outer);
    return 0;
  } catch (const std::exception& e) {
    graph->capturing.reset();
    return report(e, err, err_len);
  }
}

// Launches the captured work on the current stream.
int sgwam_cuda_graph_replay(void* handle, char* err, size_t err_len) {
  try {
    static_cast<Graph*>(handle)->graph.replay();
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

void sgwam_cuda_graph_free(void* handle) { delete static_cast<Graph*>(handle); }

// The calling thread's current stream on `device` (a capture's side stream while capturing,
// else the default stream, whose handle is null), for work queued outside ATen (NCCL).
void* sgwam_cuda_current_stream(int device) {
  return c10::cuda::getCurrentCUDAStream(static_cast<c10::DeviceIndex>(device)).stream();
}

// A marker recorded on the calling thread's current stream of `device`: waiting on it waits
// for the work queued before it only (a step's copy of its losses, not the step queued
// after it). Null with the reason in `err` on failure.
void* sgwam_cuda_event_record(int device, char* err, size_t err_len) {
  try {
    auto event = std::make_unique<c10::Event>(c10::DeviceType::CUDA);
    event->record(c10::cuda::getCurrentCUDAStream(static_cast<c10::DeviceIndex>(device)).unwrap());
    return event.release();
  } catch (const std::exception& e) {
    report(e, err, err_len);
    return nullptr;
  }
}

int sgwam_cuda_event_synchronize(void* handle, char* err, size_t err_len) {
  try {
    static_cast<c10::Event*>(handle)->synchronize();
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

void sgwam_cuda_event_free(void* handle) { delete static_cast<c10::Event*>(handle); }

}  // extern "C"
