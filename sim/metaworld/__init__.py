"""MetaWorld v3 behind the `Env` protocol: the paper's benchmark tasks, labels, camera and scripted experts."""
