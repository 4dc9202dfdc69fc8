# What one control step did and cost, and the node's fault counters.

std_msgs/Header header
uint64 step
uint64 episode
string mode
float32 margin
# The θ_m in force (margin_threshold_mode quantile: the running quantile).
float32 margin_threshold
bool gate_fired
# gate_mode verify: the cached pass's own margin fell below θ_m and the step ran again in full.
bool recomputed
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
# false while enable_output is false: the step was computed, no command was sent
bool commands_enabled
# action values the guard's step limits or workspace box changed on this step
uint32 limited_values
# runs of reuse of the patches reused on this step (this step included): element i counts
# those reused i + 1 steps in a row, the last element 8 steps or more; empty when none
uint32[] reused_age_histogram
# robots served by one process: the robots whose steps ran in this step's batched forward
# (1: alone), and how long this step waited for the engine behind the batch before it; the
# robot's latency is queue_ms + latency_ms
uint32 batch_size
float32 queue_ms
