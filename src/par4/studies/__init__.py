"""Studies built on single runs: batches, the paper's reproduction and the validation against MuJoCo."""
