"""The learned contact solver: data, features, the model ensemble, the gate, the buffer, retraining.

Importing `learner` (or its solvers, registry and buffer) never imports torch; only training
(learner.train, learner.retrain) does.
"""
