"""The learner: the action grid, the fully convolutional Q-network, the DQN objective with hindsight relabelling, training and checkpoints, and the policies that act."""
