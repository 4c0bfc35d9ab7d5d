"""One ``APIRouter`` per resource; ``sinusim.server.app`` includes them all."""
