"""The Parquet scenario store: schema, blobs, RDP segments, the ingest worker, loader, info."""
