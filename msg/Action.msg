# One action of the policy, computed from one camera image.

# The stamp and frame_id of the image it was computed from.
std_msgs/Header header
# x, y, z, roll, pitch, yaw, gripper; un-normalized.
float64[7] action
# The tokens of this action (OpenVLA-OFT with a continuous head: zeros).
uint32[7] token_ids
float32 margin
uint64 step
uint64 episode
