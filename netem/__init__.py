"""Network impairment: a pure seeded channel model in tc netem's vocabulary, and the relay."""
