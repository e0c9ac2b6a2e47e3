"""MC-dropout prediction (offline, online windows), streaming, input novelty."""
