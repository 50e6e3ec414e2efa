"""The statistics: per-episode and per-example metrics (`metrics`), and arms compared paired on
the same seeds and units with two-level bootstrap intervals and the MDE (`paired`)."""
