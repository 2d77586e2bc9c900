# The paper's budgets (PAPER.md section V), meant for a GPU or a cluster.
# Overlays config.yaml: data stages and layout are the release's already.
budget: paper
