# The policy's decision for one state (decision node output).

std_msgs/Header header

# State decided on (copied from the Features message).
uint64 state_id

# Chosen action: index into the simulator's action set and its name (e.g. "pick").
int32 action
string action_name

# Leaf of the decision tree that captured the state's binary features.
int32 leaf

# Mean observed reward of the chosen action among the training samples in that leaf,
# in [0, 1].
float32 expected_reward

# True when the leaf holds an (epsilon, delta)-action: NUSE keeps a single action, or
# every kept action has at least the naive PAC sample count.
bool resolved

# Per action (index = action): training samples observed in the leaf and their mean
# reward (NaN where none was observed).
uint32[] leaf_counts
float32[] leaf_means

# Identifier of the policy that decided (its file's content hash), and the time from
# receiving the Features message to publishing this decision [ms].
string policy_id
float32 latency_ms
