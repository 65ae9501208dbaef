import gc
import sys

from .commands.cli import main

code = main()
# The interpreter's last collection at exit walks every object the command's imports made
# (pandas, SciPy, the surrogate's tables): 0.05–0.19 s of a 1.6–2.0 s `estimate` on 2 cores,
# measured interleaved. Freezing them first puts them out of its reach; atexit handlers,
# thread joins and the flush of stdout still run as before (issue 21 §4).
gc.freeze()
sys.exit(code)
