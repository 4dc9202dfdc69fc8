# The whole action chunk planned from one observation (OpenVLA-OFT: chunk_size rows;
# OpenVLA: one). The node streams its rows on /vla/action, one per control tick.

# The stamp and frame_id of the (third-person) image it was planned from.
std_msgs/Header header
uint32 chunk_size
uint32 action_dim
# chunk_size x action_dim, row-major; each row x, y, z, roll, pitch, yaw, gripper,
# un-normalized and clipped to action_low/action_high.
float64[] actions
float32 margin
uint64 step
uint64 episode
