# What one control step did and cost, and the node's fault counters.

std_msgs/Header header
uint64 step
uint64 episode
string mode
float32 margin
float32 margin_threshold
bool gate_fired
string cache_state
uint32 static_patches
uint32 task_relevant_patches
uint32 reused_patches
float32[] layer_reuse
float64 tflops
float64 tflops_full
float32 latency_ms
uint32 dropped_frames
uint32 rejected_frames
string last_error
