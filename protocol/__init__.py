"""What travels between torquematch processes: messages, codec, bus, node base."""
