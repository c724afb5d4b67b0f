"""Dataset -> MCAP bag converters, a bag player with /clock, inspection, a synthetic world."""
