# One discrete action for the world model: an index into the latent-action codebook.
# Sent by planners/users on genie4d/action_cmd, and by the world model on genie4d/latent_action
# (then `source` is "inferred" and `probabilities` holds the posterior over the codebook).

string SOURCE_USER = "user"
string SOURCE_PLANNER = "planner"
string SOURCE_INFERRED = "inferred"

std_msgs/Header header
# Index into the codebook, 0 <= action < codebook_size.
uint8 action
# Number of entries of the codebook the index refers to (8 for the shipped model).
uint8 codebook_size
# Optional distribution over the codebook (empty, or codebook_size values summing to 1).
float32[] probabilities
# Who chose the action: one of SOURCE_* above.
string source
# Number of world-model steps to roll out under this action (0 = one step).
uint32 horizon
