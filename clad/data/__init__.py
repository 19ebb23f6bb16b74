"""Reading a store's windows for training and evaluation: named batches, the batch planner, validation splits."""
