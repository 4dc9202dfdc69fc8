# One action of the policy: one control tick's row of the chunk planned from one image.

# The stamp and frame_id of the image it was computed from.
std_msgs/Header header
# x, y, z, roll, pitch, yaw, gripper; un-normalized.
float64[7] action
# The tokens of this action (OpenVLA-OFT with a continuous head: zeros).
uint32[7] token_ids
float32 margin
uint64 step
uint64 episode
# This action's row in its chunk (/vla/action_chunk); OpenVLA: always 0.
uint32 chunk_index
