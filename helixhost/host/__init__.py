"""The print host: ``printing`` (the print controller in parts), ``pipeline`` (worker processes),
``store`` (SQLite), ``settings``, ``api`` + ``openapi`` (HTTP), ``daemon`` (composition root, ``serve``),
``logs``, ``report``. Uses every earlier stage; nothing below imports it.
"""
