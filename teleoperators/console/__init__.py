"""The browser console: a page per live pilot, served by the station that hosts the pilot (DESIGN.md §4).

`config.py` its settings, `protocol.py` the page's messages and their validation (pure), `server.py` the web
server (a child process of the station: Starlette + uvicorn), `driver.py` the station side (starts the
server, hands the latest sample to the pilot's `LiveOperator`, writes the view the page draws).
"""
