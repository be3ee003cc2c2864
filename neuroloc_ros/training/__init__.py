"""Training NeuroLoc: config, transforms, the torch dataset, the loop and DDP."""
