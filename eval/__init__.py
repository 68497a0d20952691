"""The fusion and evaluation library: methods, fusion, metrics, the paper's protocol and the experiment; the fusion
node in eval/node/, benchmarks in eval/bench/, commands in eval/tools/."""

__all__ = ["bench", "node", "tools", "ami", "bandwidth", "cameracal", "codehash", "experiment", "figures", "fusion", "cellvote",
           "colourwords", "groundtruth", "interleave", "lda_peer", "matching", "methods", "metrics", "mission",
           "protocol", "recording", "report", "robustness", "runcache", "tasks"]
