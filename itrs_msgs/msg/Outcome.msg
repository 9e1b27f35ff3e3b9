# One simulator run: action `action` tried on state `state_id`. Published by the
# trainer for every simulation it stores, so that a recorded bag carries the training
# data (features + reward) and can be fed back to a trainer.

std_msgs/Header header

uint64 state_id
int32 action
string action_name

# True when the run moved the world on (the transition), false for a trial run that
# left the state as it was.
bool committed

# Reward in [0, 1] and its ingredients (see Simulate.srv).
float32 reward
uint32 boxes_unloaded
uint32 boxes_dropped
float32 damage
uint64 next_state_id
bool trailer_empty

# Perception feature vector x = Phi(v) of state_id that the encoder consumes: the
# row-major depth map followed by EHCPBU.
float32[] features
