# One cycle per run (torch OneCycleLR, cosine): up to optim.lr over the first pct_start of the
# optimiser steps, then down; the rate starts at optim.lr / 25.
name: onecycle
pct_start: 0.3
