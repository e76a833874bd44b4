"""Learning: the Gymnasium env, the paper's reward terms, LSTM-DDPG training, evaluation and actor export."""
