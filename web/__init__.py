"""Presentation: the dashboard page (``static/``) and the viser 3-D scene (``scene``).

``sinusim.web.app.create_web_app`` composes them with the server's app. The
page talks to the server only through the REST/WS API; the scene reads the
runtime's snapshot.
"""
