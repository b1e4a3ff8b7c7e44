"""Reading sources: replay buffers and rollouts in their own layouts, as `Source`s for the writer.

Each `--format` of `lerobot-sodp-convert` is one reader module registered in `formats`; all of them check
shapes and values with `validate` before a frame is written, and list episode lengths first (`npz_header`
reads only the .npy headers) so that `select` can pick whole episodes before any frame is loaded.
"""
