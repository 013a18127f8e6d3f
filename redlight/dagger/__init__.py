"""DAgger with the world's expert as labeller: drive the policy in train-split scenarios, label every replan's
observation with the expert's plan from the driven state, aggregate and fine-tune, round by round."""
