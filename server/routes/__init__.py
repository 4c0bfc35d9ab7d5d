"""One ``APIRouter`` per resource; ``server.app`` includes them all."""
