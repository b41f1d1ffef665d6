"""Networks: encoders, the GRU belief, actor, critic, discriminator and the belief regularizers."""
