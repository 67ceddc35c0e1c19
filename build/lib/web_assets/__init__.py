"""The studio's page (index.html, app.js, style.css), installed as package data so that
`studio.server` finds it in an editable and in a regular install alike."""
