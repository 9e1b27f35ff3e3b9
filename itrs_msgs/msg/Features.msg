# Perception features of one simulator state, computed from its VoxelGrid alone
# (the paper's map Phi: voxels -> depth map + EHCPBU).

std_msgs/Header header

# State these features describe (copied from the VoxelGrid).
uint64 state_id

# Down-sampled depth map (the paper: 54 x 54 projected on the x-z plane facing the
# robot, then 8 x 8). Row-major, depth_rows * depth_cols values; row 0 is the top
# (highest z), column 0 the smallest x. Each value is the distance from the trailer's
# open end (y = 0) to the first occupied voxel along +y, divided by the grid's depth
# extent: 0 = a surface right at the front, 1 = nothing seen (empty to the back).
uint32 depth_rows
uint32 depth_cols
float32[] depth

# EHCPBU: estimated number of boxes a PICK at pick_point would unload, the occupied
# voxel volume inside the plunger footprint divided by the normalised box volume; >= 0,
# 0 on an empty trailer.
float32 ehcpbu

# The heuristic pick location (centre of the plunger face on the pile) in
# header.frame_id [m]; meaningful only when pick_valid is true.
geometry_msgs/Point pick_point
bool pick_valid

# Fraction of the grid's voxels that are OCCUPIED (0 means nothing left to unload).
float32 occupied_fraction

# The feature vector x = Phi(v) the learner consumes: for the trailer, the depth map
# above (row-major) followed by ehcpbu; for backends without a voxel grid (the
# synthetic problem), their own features. Never empty in a valid message.
float32[] vector
