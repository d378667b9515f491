"""One run: its status and warnings, metrics, directory, provenance, summary and the pipeline
that builds, designs, simulates and writes it."""
