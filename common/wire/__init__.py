"""Wire: datagram fragments and reassembly, replies and probes, the link model. Sans-IO."""
