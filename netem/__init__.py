"""Network impairment: a pure, seeded channel model with tc netem's vocabulary, and the relay process."""
