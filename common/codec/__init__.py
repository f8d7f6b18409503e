"""Feature codec: percentile clipping, quantization, lossless compression and the frame format. Sans-IO."""
