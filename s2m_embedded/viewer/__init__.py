"""The browser viewer: `s2m view FILE` plays a pose file, `--view` on `s2m run` / `s2m replay` shows
the live poses (server.py), in a page of plain JavaScript (page.html) that needs nothing but this
server: the skeleton in 3D over the floor grid, each foot's contact, both insoles' pressure as a
heat map under the feet and beside them, the ground truth beside the reconstruction when the file
has one, orbit (drag) and zoom (wheel), play/pause and a scrub bar for files.
"""
