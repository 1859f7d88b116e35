"""What a run pays for the features of a scene it does not use."""
