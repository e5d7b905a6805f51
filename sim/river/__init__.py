"""RiverFollow: a seeded river world, its pinhole camera renderer, the Gymnasium env,
a scripted follower and a top-down map (numpy + OpenCV only)."""
