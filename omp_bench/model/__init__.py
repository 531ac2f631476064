"""Networks shared by every method: DP3's point-cloud encoder, the ConditionalUnet1D, normaliser, EMA."""
