# No callbacks of ours (Lightning's own default checkpointing only): no resume, no per-step seeds.
{}
