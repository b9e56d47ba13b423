"""Applications: the video loop, the demo, evaluations, the benchmark and engine converters."""
