"""Learning: the descriptor networks, the triplet training loop, label sets and embedding of a sequence."""
