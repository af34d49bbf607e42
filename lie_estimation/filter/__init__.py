"""The filter: process models, the ESKF and its scalar SE(2) form, the Timeline, state augmentations."""
