# Voxel occupancy grid of the trailer as the robot's sensor sees it (one simulator state).
#
# Frame (header.frame_id, default "trailer"), as in the paper: x across the trailer
# (lateral, metres, 0 at the left wall seen from the robot), y depth into the trailer
# (away from the robot, 0 at the trailer's open end), z up (0 at the floor).
#
# Occlusion: the sensor sits at the robot, looking along +y. A voxel on a sensor ray
# before the first surface is FREE, the first surface voxel is OCCUPIED, and everything
# behind it on that ray is UNKNOWN. Occluded space is never reported as occupied.

uint8 FREE = 0
uint8 OCCUPIED = 1
uint8 UNKNOWN = 2

string ENCODING_OCCUPANCY_U8 = "occupancy_u8"

std_msgs/Header header

# Simulator state this grid observes (the same id the Simulate service takes).
uint64 state_id

# Edge length of one cubic voxel [m], > 0.
float32 resolution

# Position of the minimum corner of voxel (0, 0, 0) in header.frame_id [m].
geometry_msgs/Point origin

# Number of voxels along x (width), y (depth) and z (height); each >= 1.
uint32 size_x
uint32 size_y
uint32 size_z

# Layout of data; only ENCODING_OCCUPANCY_U8 is defined: one byte per voxel, each one of
# FREE, OCCUPIED or UNKNOWN. Any other encoding is rejected by the receivers.
string encoding

# size_x * size_y * size_z bytes, C order over [x][y][z]:
#   data[(ix * size_y + iy) * size_z + iz] is voxel (ix, iy, iz),
# whose centre is origin + resolution * (ix + 0.5, iy + 0.5, iz + 0.5).
# A grid whose length does not match its sizes is rejected, never half-processed.
uint8[] data
