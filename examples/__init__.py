"""Examples that run as they are (and are tested): start from these to plug in your own model."""
