# One action of the policy, computed from one camera image.

# The stamp and frame_id of the image it was computed from.
std_msgs/Header header
# x, y, z, roll, pitch, yaw, gripper; un-normalized.
float64[7] action
uint32[7] token_ids
float32 margin
uint64 step
uint64 episode
