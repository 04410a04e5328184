"""The WOMD wire formats: TFRecord framing, the tf.Example codec, the feature schema (SPEC §1)."""
