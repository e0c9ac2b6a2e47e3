"""What users run: the CLI and its back-ends (predict, demo, bench)."""
