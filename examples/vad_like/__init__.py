"""Reference VAD-like planner on highway-env: data, model, training, closed-loop evaluation."""
