"""`ecd bench ingest|synth|sim|model`: throughput benchmarks (results in docs/benchmarks.md)."""
